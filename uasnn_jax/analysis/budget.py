"""Thrust budget: can the thrusters hold the vehicle against a current? (docs/model.md §2, issue 3)

The largest pure surge force is a small linear program,
    max τ_x  s.t.  τ = B₀ diag(1 − k) u,  τ_{y,z,K,M,N} = 0,  |u_i| ≤ u_max,
solved exactly by enumerating the vertices of the feasible polytope (8 variables, 5
equalities: at a vertex at least 3 thrusters sit at ±u_max). The steady surge force that a
current of speed V needs is the truth model's drag (D_L + D_Q V) V.
"""

from __future__ import annotations

import itertools

import numpy as np


def max_surge_force(B0, u_max, k=None):
    """The largest surge force with every other component of τ zero; also the thrusts."""
    B = np.asarray(B0, dtype=float)
    n = B.shape[1]
    c = np.broadcast_to(np.asarray(u_max, dtype=float), (n,))
    k = np.zeros(n) if k is None else np.asarray(k, dtype=float)
    Be = B * (1.0 - k)[None, :]
    objective, E = Be[0], Be[1:]
    m = E.shape[0]
    best, best_u = -np.inf, None
    for free in itertools.combinations(range(n), m):
        fixed = [i for i in range(n) if i not in free]
        Ef = E[:, list(free)]
        if np.linalg.matrix_rank(Ef) < m:
            continue
        for signs in itertools.product((-1.0, 1.0), repeat=len(fixed)):
            u = np.zeros(n)
            u[fixed] = np.asarray(signs) * c[fixed]
            u[list(free)] = np.linalg.solve(Ef, -E[:, fixed] @ u[fixed])
            if np.all(np.abs(u) <= c * (1 + 1e-9)) and objective @ u > best:
                best, best_u = float(objective @ u), u
    return best, best_u


def steady_surge_force(damping_linear_u, damping_quadratic_u, speed):
    """Drag (D_L + D_Q |V|) V of the surge axis at relative speed V."""
    speed = np.asarray(speed, dtype=float)
    return (damping_linear_u + damping_quadratic_u * np.abs(speed)) * speed


def sustainable_speed(damping_linear_u, damping_quadratic_u, force):
    """The speed V at which the surge drag equals ``force`` (inverse of the above)."""
    dl, dq = damping_linear_u, damping_quadratic_u
    return (-dl + np.sqrt(dl**2 + 4.0 * dq * force)) / (2.0 * dq)


def thrust_budget(scenario, u_max_values=(60.0, 85.0), fault_k1=0.6):
    """The budget of docs/model.md §2 for one (unbatched) scenario's truth model and layout.

    The paper's current V_c = A sin(ωt − π/2) + A peaks at 2A, so the largest sustainable
    amplitude is half the sustainable speed.
    """
    truth = scenario.truth
    dl, dq = float(truth.damping_linear[0]), float(truth.damping_quadratic[0])
    A = float(scenario.current.amplitude)
    out = {
        "surge_drag_coefficients": {"linear": dl, "quadratic": dq},
        "current_amplitude": A,
        "peak_current_speed": 2 * A,
        "force_needed_at_peak": float(steady_surge_force(dl, dq, 2 * A)),
        "limits": [],
    }
    n = np.shape(scenario.B0)[1]
    for u_max in u_max_values:
        for k1 in (0.0, fault_k1):
            k = np.zeros(n)
            k[0] = k1
            force, thrusts = max_surge_force(scenario.B0, u_max, k)
            speed = float(sustainable_speed(dl, dq, force))
            out["limits"].append({
                "u_max": u_max, "k_thruster1": k1, "max_surge_force": force,
                "thrusts": [float(v) for v in thrusts],
                "sustainable_speed": speed, "sustainable_amplitude": speed / 2,
            })
    return out
