"""Thrust budget: what the thrusters can deliver (docs/model.md §2 and §10).

One linear program serves every question of this module, the minimax allocation
    t*(τ) = min ‖u / u_max‖_∞  s.t.  B₀ diag(1 − k) u = τ,
the smallest share of the thrust limits that delivers the generalised force τ exactly
(t* ≤ 1: τ is within the budget; t* = ∞: no thrust delivers it). It is solved exactly by
enumerating vertices, vectorised over any batch of (B, τ): with n thrusters and m = 6 rows,
an optimal vertex has n − m + 1 thrusters at ±t (the rest solve an m × m system), so the
C(n, n − m + 1) · 2^(n − m) candidates (224 for the 8-thruster layout) are each one linear
solve, and the feasible one with the smallest t is the optimum.

The largest pure surge force (the paper study's budget) is 1 / t*(e_x); the steady surge force a
current of speed V needs is the truth model's drag (D_L + D_Q V) V.
"""

from __future__ import annotations

import functools
import itertools

import numpy as np

SINGULAR = 1e-10  # |det| below this share of Hadamard's bound: not a vertex
LOST_FLOOR = 1e-9  # a thruster at total loss keeps this share of its column (the allocation keeps rank m)
SLACK = 1e-9  # relative tolerance of |w_free| ≤ t


@functools.lru_cache(maxsize=None)
def _candidates(n, m):
    """Static index tables of the vertex candidates: free columns (K, m − 1), saturated columns
    (K, n − m + 1) and their signs (first sign +1: the opposite pattern is the same vertex of −t)."""
    k = n - m + 1
    free, sat, sign = [], [], []
    for s in itertools.combinations(range(n), k):
        rest = [i for i in range(n) if i not in s]
        for tail in itertools.product((-1.0, 1.0), repeat=k - 1):
            free.append(rest)
            sat.append(s)
            sign.append((1.0,) + tail)
    return np.asarray(free), np.asarray(sat), np.asarray(sign)


def minimax_thrust(B, tau):
    """t*(τ) and the optimal normalised thrusts w = u / u_max, for every τ.

    B: (..., m, n) effective allocation of full row rank m (``effective_allocation``);
    tau: (..., T, m), T generalised forces per allocation. Returns t (..., T) (∞ where no
    thrust delivers τ) and w (..., T, n) (NaN there). numpy float64, exact up to round-off.
    """
    B = np.asarray(B, dtype=float)
    tau = np.asarray(tau, dtype=float)
    m, n = B.shape[-2:]
    if n < m:
        raise ValueError(f"minimax_thrust: need at least {m} thrusters, got {n}")
    free, sat, sign = _candidates(n, m)
    Bf = np.moveaxis(B[..., :, free], -3, -2)  # (..., K, m, m − 1)
    t_col = np.einsum("...mKk,Kk->...Km", B[..., :, sat], sign)  # (..., K, m)
    A = np.concatenate([Bf, t_col[..., None]], axis=-1)  # (..., K, m, m)
    bound = np.prod(np.linalg.norm(A, axis=-2), axis=-1)
    regular = np.abs(np.linalg.det(A)) > SINGULAR * np.maximum(bound, np.finfo(float).tiny)
    A_inv = np.linalg.inv(np.where(regular[..., None, None], A, np.eye(m)))
    K = A_inv.shape[-3]
    x = A_inv.reshape(A_inv.shape[:-3] + (K * m, m)) @ np.swapaxes(tau, -1, -2)  # (..., K m, T)
    x = np.moveaxis(x.reshape(x.shape[:-2] + (K, m, x.shape[-1])), -1, -3)  # (..., T, K, m)
    w_free, t = x[..., :-1], x[..., -1]
    size = np.abs(t)
    ok = regular[..., None, :] & np.all(np.abs(w_free) <= size[..., None] * (1 + SLACK) + 1e-12, axis=-1)
    t_ok = np.where(ok, size, np.inf)
    best = np.argmin(t_ok, axis=-1)  # (..., T)
    t_best = np.take_along_axis(t_ok, best[..., None], -1)[..., 0]
    # the thrusts of the best vertex: free columns from the solve, saturated ones at ±t
    pick = lambda a: np.take_along_axis(a, best[..., None, None], -2)[..., 0, :]
    w = np.zeros(t_best.shape + (n,))
    w_f = pick(w_free)
    t_sgn = np.take_along_axis(t, best[..., None], -1)[..., 0]
    np.put_along_axis(w, np.broadcast_to(free[best], w_f.shape), w_f, -1)
    w_s = sign[best] * t_sgn[..., None]
    np.put_along_axis(w, np.broadcast_to(sat[best], w_s.shape), w_s, -1)
    w = np.where(np.isfinite(t_best)[..., None], w, np.nan)
    return t_best, w


def effective_allocation(B0, u_max, k):
    """B₀ diag((1 − k) u_max) with 1 − k floored at ``LOST_FLOOR``: the vertex enumeration needs
    full row rank, and a demand that only a lost thruster could meet then costs it ~10⁹ times its
    limit (far beyond the budget) instead of being undefined. numpy or jnp, any batch."""
    xp = np if isinstance(B0, np.ndarray) else __import__("jax.numpy", fromlist=["numpy"])
    scale = xp.maximum(1.0 - k, LOST_FLOOR) * u_max
    return B0 * scale[..., None, :]


def max_surge_force(B0, u_max, k=None):
    """The largest surge force with every other component of τ zero, and its thrusts: 1 / t*(e_x)."""
    B = np.asarray(B0, dtype=float)
    n = B.shape[1]
    c = np.broadcast_to(np.asarray(u_max, dtype=float), (n,))
    k = np.zeros(n) if k is None else np.asarray(k, dtype=float)
    e_x = np.zeros((1, B.shape[0]))
    e_x[0, 0] = 1.0
    t, w = minimax_thrust(effective_allocation(B, c, k), e_x)
    return float(1.0 / t[0]), w[0] * c / t[0]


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


def minimax_share(B, tau):
    """t*(τ) of ``minimax_thrust`` in JAX (jnp, any batch, jit/vmap/grad): the same vertex enumeration,
    the feasible vertex with the smallest |t| chosen with ``where``, so that t* is differentiable
    wherever the optimal vertex is unique (almost everywhere), its gradient that of the optimal
    vertex's linear solve. B (..., m, n), tau (..., T, m) → t (..., T) (∞ where no thrust delivers τ).
    The numpy ``minimax_thrust`` stays the arbiter of a study's numbers."""
    import jax.numpy as jnp

    from ..backend import small_inverse

    m, n = B.shape[-2:]
    free, sat, sign = _candidates(n, m)
    Bf = jnp.moveaxis(B[..., :, free], -3, -2)  # (..., K, m, m − 1)
    t_col = jnp.einsum("...mKk,Kk->...Km", B[..., :, sat], jnp.asarray(sign, B.dtype))
    A = jnp.concatenate([Bf, t_col[..., None]], axis=-1)  # (..., K, m, m)
    bound = jnp.prod(jnp.linalg.norm(A, axis=-2), axis=-1)
    # each vertex's system is inverted once and applied to every τ (as ``minimax_thrust`` does), without
    # a LAPACK call (``backend.small_inverse``)
    A_inv, det = small_inverse(A)
    regular = jnp.abs(det) > SINGULAR * jnp.maximum(bound, jnp.finfo(B.dtype).tiny)
    A_inv = jnp.where(regular[..., None, None], A_inv, jnp.eye(m, dtype=B.dtype))
    x = jnp.einsum("...Kij,...Tj->...TKi", A_inv, tau)  # (..., T, K, m)
    w_free, t = x[..., :-1], x[..., -1]
    size = jnp.abs(t)
    ok = regular[..., None, :] & jnp.all(jnp.abs(w_free) <= size[..., None] * (1 + SLACK) + 1e-12, axis=-1)
    return jnp.min(jnp.where(ok, size, jnp.inf), axis=-1)
