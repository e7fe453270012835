"""The same closed loop as a plain NumPy per-step loop: the benchmark's honest baseline.

It shares the parameter values (imported constants) but none of the JAX code: the model,
envelope, transformation, observer, law and RK4 are written again here with NumPy, for one
scenario (straight line, table3 envelope, TSPPC, one fault profile). ``benchmarks/throughput.py``
times it against the JAX rollout and checks both give the same trajectory.
"""

from __future__ import annotations

import math

import numpy as np

from uasnn_jax.control.envelope import RATE, RHO0, RHO_INF, TF_TABLE3
from uasnn_jax.control.gains import PAPER_GAINS
from uasnn_jax.physics.thrusters import THRUSTER_DIRECTIONS, THRUSTER_POSITIONS
from uasnn_jax.physics.vehicle import ADDED_MASS, GRAVITY, INERTIA, LINEAR_DAMPING, MASS, METACENTRIC_HEIGHT, QUADRATIC_DAMPING


def make(model_error=0.2, amplitude=0.25, u_max=60.0):
    r = np.asarray(THRUSTER_POSITIONS)
    d = np.asarray(THRUSTER_DIRECTIONS)
    B0 = np.concatenate([d, np.cross(r, d)], axis=1).T
    scale = 1 + model_error
    nominal = dict(m=MASS, I=np.asarray(INERTIA), MA=np.asarray(ADDED_MASS), DL=np.asarray(LINEAR_DAMPING),
                   DQ=np.asarray(QUADRATIC_DAMPING), bg=METACENTRIC_HEIGHT)
    truth = {k: v * scale for k, v in nominal.items()}
    return dict(B0=B0, B0_pinv=np.linalg.pinv(B0), nominal=nominal, truth=truth, A=amplitude, u_max=u_max,
                gains={k: np.full(6, v) for k, v in PAPER_GAINS.items()})


def rot(phi, th, psi):
    cf, sf, ct, st, cp, sp = math.cos(phi), math.sin(phi), math.cos(th), math.sin(th), math.cos(psi), math.sin(psi)
    R = np.array([[cp * ct, -sp * cf + cp * st * sf, sp * sf + cp * cf * st],
                  [sp * ct, cp * cf + sf * st * sp, -cp * sf + st * sp * cf],
                  [-st, ct * sf, ct * cf]])
    T = np.array([[1, sf * st / ct, cf * st / ct], [0, cf, -sf], [0, sf / ct, cf / ct]])
    Tinv = np.array([[1, 0, -st], [0, cf, ct * sf], [0, -sf, ct * cf]])
    return R, T, Tinv


def J_apply(eta, x):
    R, T, _ = rot(*eta[3:])
    return np.concatenate([R @ x[:3], T @ x[3:]])


def passive(p, eta, nu, nu_c, nu_c_dot):
    mrb = np.array([p["m"]] * 3 + list(p["I"]))
    nur = nu - nu_c
    a, b = mrb[:3] * nu[:3], mrb[3:] * nu[3:]
    c_rb = np.concatenate([np.cross(nu[3:], a), np.cross(nu[:3], a) + np.cross(nu[3:], b)])
    a, b = p["MA"][:3] * nur[:3], p["MA"][3:] * nur[3:]
    c_a = np.concatenate([np.cross(nur[3:], a), np.cross(nur[:3], a) + np.cross(nur[3:], b)])
    W = p["m"] * GRAVITY * p["bg"]
    g = np.array([0, 0, 0, W * math.cos(eta[4]) * math.sin(eta[3]), W * math.sin(eta[4]), 0])
    return p["MA"] * nu_c_dot - c_rb - c_a - (p["DL"] + p["DQ"] * np.abs(nur)) * nur - g


def envelope(t):
    k, tf = RATE, TF_TABLE3
    a0 = 2 * tf * k / math.pi
    e = math.exp(-k * tf)
    a4 = (RHO0 - RHO_INF) / (1 - (a0**2 + a0 + 1) * e)
    a1, a2, a3 = RHO0 + (a0 * e - 1) * a4, a0**2 * a4 * e, -a0 * a4 * e
    if t > tf:
        return RHO_INF, 0.0, 0.0
    w = math.pi / (2 * tf)
    return (a1 + a2 * math.sin(w * t) + a3 * math.cos(w * t) + a4 * math.exp(-k * t),
            a2 * w * math.cos(w * t) - a3 * w * math.sin(w * t) - k * a4 * math.exp(-k * t),
            -a2 * w * w * math.sin(w * t) - a3 * w * w * math.cos(w * t) + k * k * a4 * math.exp(-k * t))


def desired(t):
    return (np.array([1.5 + 0.1 * t, 1.5, 1.5 - 0.1 * t, 0, 0, 0]), np.array([0.1, 0, -0.1, 0, 0, 0]), np.zeros(6))


def fault_k(t):  # abrupt (37) on thruster 1
    k = np.zeros(8)
    k[0] = 0.6 if t >= 50 else 0.0
    return k


def rhs(t, x, z_a, P, lo, hi):
    g = P["gains"]
    eta, nu, zD, Is = x[:6], x[6:12], x[12:18], x[18:]
    ed, edd, eddd = desired(t)
    rho, rd, rdd = envelope(t)
    eta_dot = J_apply(eta, nu)
    h = 1e-7  # J̇ν by a central difference of J(η)ν along η̇ (accurate to ~1e-9 here)
    J_dot_nu = (J_apply(eta + h * eta_dot, nu) - J_apply(eta - h * eta_dot, nu)) / (2 * h)
    e, e_dot = eta - ed, eta_dot - edd
    width = hi - lo
    z = np.clip(e / rho, lo + 1e-3 * width, hi - 1e-3 * width)
    e = z * rho
    A_, B_ = z - lo, hi - z
    dS, d2S = 0.5 * (1 / A_ + 1 / B_), 0.5 * (-1 / A_**2 + 1 / B_**2)
    rel = e_dot - e * rd / rho
    r = dS / rho
    r_dot = d2S * rel / rho**2 - dS * rd / rho**2
    eps = 0.5 * (np.log(A_) - np.log(B_))
    eps_dot = r * rel
    s = g["lam"] * eps + eps_dot
    V = g["lam"] * eps_dot + r_dot * rel - r * ((e_dot * rd + e * rdd) / rho - e * rd**2 / rho**2)
    n = P["nominal"]
    m0 = np.array([n["m"]] * 3 + list(n["I"])) + n["MA"]
    G = J_dot_nu + J_apply(eta, passive(n, eta, nu, np.zeros(6), np.zeros(6)) / m0) - eddd
    D_hat = zD + g["K1"] * s + g["P"] * Is
    R, T, Tinv = rot(*eta[3:])
    w = -V / r - G - g["K2"] * s - g["K4"] * z_a - D_hat
    u = P["B0_pinv"] @ (m0 * np.concatenate([R.T @ w[:3], Tinv @ w[3:]]))
    u_c = np.clip(u, -P["u_max"], P["u_max"])
    Huc = J_apply(eta, P["B0"] @ u_c / m0)
    L = g["K1"] * r
    zD_dot = -L * zD - L * (G + Huc + V / r + g["K1"] * s + g["P"] * Is)
    A = P["A"]
    vc = (A * math.sin(0.1 * t - math.pi / 2) + A) * np.array([1.0, 0, 0])
    vcd = A * 0.1 * math.cos(0.1 * t - math.pi / 2) * np.array([1.0, 0, 0])
    lin = R.T @ vc
    nu_c = np.concatenate([lin, np.zeros(3)])
    nu_c_dot = np.concatenate([R.T @ vcd - np.cross(nu[3:], lin), np.zeros(3)])
    tau = P["B0"] @ ((1 - fault_k(t)) * u_c)
    tr = P["truth"]
    mt = np.array([tr["m"]] * 3 + list(tr["I"])) + tr["MA"]
    nu_dot = (tau + passive(tr, eta, nu, nu_c, nu_c_dot)) / mt
    H = np.concatenate([R @ (P["B0"][:3] / m0[:3, None]), T @ (P["B0"][3:] / m0[3:, None])])
    return np.concatenate([eta_dot, nu_dot, zD_dot, s]), (u, u_c, H, s)


def simulate(P, eta0, nu0, n_steps, dt=0.01, sigma=1e-3):
    g = P["gains"]
    ed0 = desired(0.0)[0]
    e0 = eta0 - ed0
    lo, hi = np.where(e0 >= 0, 0.0, -1.0), np.where(e0 >= 0, 1.0, 0.0)
    x = np.concatenate([eta0, nu0, np.zeros(12)])
    z_a0 = np.full(6, 2 * sigma / math.sqrt(6))
    _, (_, _, _, s0) = rhs(0.0, x, z_a0, P, lo, hi)
    x[12:18] = -g["K1"] * s0
    z_a = z_a0
    out = np.empty((n_steps, 6))
    for i in range(n_steps):
        t = i * dt
        out[i] = x[:6]
        k1, (u, u_c, H, _) = rhs(t, x, z_a, P, lo, hi)
        k2, _ = rhs(t + dt / 2, x + dt / 2 * k1, z_a, P, lo, hi)
        k3, _ = rhs(t + dt / 2, x + dt / 2 * k2, z_a, P, lo, hi)
        k4, _ = rhs(t + dt, x + dt * k3, z_a, P, lo, hi)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        du = u - u_c
        nz2 = z_a @ z_a
        if nz2 >= sigma**2:
            c = np.sum(H**2) * (du @ du) / (2 * nz2)
            z_a = (z_a - dt * H @ du) / (1 + dt * (g["K3"] + c))
    return out


def benchmark(n_steps=1000):
    """Steps per second of this loop (one scenario), and its largest difference in η from the
    JAX rollout of the same scenario (the check that both compute the same thing)."""
    import time

    import jax

    import uasnn_jax as u

    jax.config.update("jax_enable_x64", True)
    P = make()
    sc = u.paper_scenario("straight", "abrupt", current_amplitude=0.25, duration=n_steps * 0.01)
    eta0, nu0 = np.asarray(sc.eta0), np.asarray(sc.nu0)
    t0 = time.perf_counter()
    eta_np = simulate(P, eta0, nu0, n_steps)
    seconds = time.perf_counter() - t0
    eta_jax = np.asarray(u.simulate(sc, u.paper_gains()).trace.eta)
    return {"steps": n_steps, "seconds": seconds, "scenario_steps_per_s": n_steps / seconds,
            "max_abs_difference_to_jax_eta": float(np.abs(eta_np - eta_jax).max())}
