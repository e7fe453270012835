"""The closed loop as a user would write it by hand: a Numba loop over flat arrays, the benchmark's peer.

    pip install -e ".[bench]"        # numba: a benchmark dependency only, never the package's

It shares none of the JAX code: the vehicle (docs/model.md §2), the current (34), the faults' k(t)
(§2's slot formula), the trajectories (38)/(39), the envelopes (3)/(5)–(6), the transformation
(12)–(18), TSPPC's observer (24), law (25) and auxiliary system (23), RK4 with the sub-stepping policy of
§8, the end-of-rollout checks of §4 and the headline metrics of §9 are written again here, scalar by
scalar. It reads the *same* scenarios as the library (``flatten`` turns a batched ``Scenario`` into one
row of numbers per scenario), so both fly identical, distinct draws; ``prange`` runs the scenarios on
Numba's threads (float64, no fast-math). ``benchmarks/throughput.py`` checks its metrics against
``run_rollouts`` before timing it.

What a hand-written loop does that the library's does differently, on purpose: the time signals are
evaluated at the step's three stage times and reused by stages 2 and 3 (as ``sim.signals.tabulate``
does), the envelope's coefficients (6) are computed once per scenario, and the auxiliary system's
input matrix H is formed only on a step that saturates (otherwise Δu = 0 and (23) reduces to
z_a/(1 + dt K₃)).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from uasnn_jax.sim.stepping import SUBSTEPPING
from uasnn_jax.sim.validation import SINGULAR_MARGIN
from uasnn_jax.control.transform import CLAMP_MARGIN

(STIFF1, N1), (STIFF2, N2) = SUBSTEPPING
THETA_LIMIT = math.pi / 2 - SINGULAR_MARGIN

# one row per scenario: the offsets of each field (sizes in _FIELDS)
_FIELDS = (("truth", 24), ("nominal", 24), ("B0", 48), ("B0_pinv", 48), ("u_max", 8), ("traj", 14),
           ("env", 31), ("current", 4), ("fault", 20), ("eta0", 6), ("nu0", 6), ("sigma", 1), ("aux", 2),
           ("dt", 1))
_OFF = {}
_at = 0
for _name, _size in _FIELDS:
    _OFF[_name] = _at
    _at += _size
ROW = _at
TRUTH, NOMINAL, B0, B0P, UMAX, TRAJ = (_OFF[k] for k in ("truth", "nominal", "B0", "B0_pinv", "u_max", "traj"))
ENV, CUR, FAULT, ETA0, NU0, SIGMA, AUX, DT = (_OFF[k] for k in ("env", "current", "fault", "eta0", "nu0",
                                                                "sigma", "aux", "dt"))
METRICS = ("max_ratio", "max_ratio_after_onset", "int_epsilon2", "int_e2", "int_uc2", "int_du2", "n_valid",
           "saturated_steps", "substepped_steps", "t_end", "alive")


def _vehicle(v):
    return np.concatenate([[v.mass], v.inertia, v.added_mass, v.damping_linear, v.damping_quadratic, [v.bg],
                           [v.gravity]])


def flatten(scenarios) -> np.ndarray:
    """A batched ``Scenario`` (leading batch axis, any float dtype) as (B, ROW) float64 rows."""
    import jax

    sc = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64) if np.asarray(a).dtype != bool
                                else np.asarray(a), jax.device_get(scenarios))
    rows = []
    for b in range(np.shape(sc.dt)[0]):
        one = jax.tree_util.tree_map(lambda a: a[b], sc)
        B0m = one.B0
        pinv = B0m.T @ np.linalg.inv(B0m @ B0m.T)
        t, e, c, f = one.trajectory, one.envelope, one.current, one.fault
        rows.append(np.concatenate([
            _vehicle(one.truth), _vehicle(one.nominal), B0m.ravel(), pinv.ravel(), one.u_max,
            t.offset, t.velocity, [t.radius, t.omega],
            e.rho0, e.rho_inf, e.k, e.tf, e.delta, [float(e.finite_time)],
            [c.amplitude, c.omega, c.phase, c.heading],
            f.thruster, f.onset, f.severity, f.ramp, f.amplitude, f.omega_ramp, f.omega_hold, f.on_time,
            f.off_time, f.permanent_after,
            one.eta0, one.nu0, [one.sigma], [float(one.aux_enabled), float(one.aux_variant)], [one.dt]]))
    out = np.asarray(rows, np.float64)
    assert out.shape[1] == ROW, (out.shape, ROW)
    return out


def gains_row(gains) -> np.ndarray:
    """TSPPC's gains (λ, K₁, K₂, K₃, K₄, P; each (6,)) as a (6, 6) float64 array."""
    return np.stack([np.asarray(getattr(gains, k), np.float64) for k in ("lam", "K1", "K2", "K3", "K4", "P")])


# ---------------------------------------------------------------- time signals
# sig layout: eta_d 0, eta_d_dot 6, eta_d_ddot 12, rho 18, rho_dot 24, rho_ddot 30, k 36 (8), v_c 44, v_c_dot 47


@njit(cache=True)
def _coefficients(p, coef):
    """(6) per axis: a₁ … a₄ (coef[0:24], axis-major)."""
    for i in range(6):
        rho0, rinf, k, tf = p[ENV + i], p[ENV + 6 + i], p[ENV + 12 + i], p[ENV + 18 + i]
        a0 = 2.0 * tf * k / math.pi
        decay = math.exp(-k * tf)
        a4 = (rho0 - rinf) / (1.0 - (a0 * a0 + a0 + 1.0) * decay)
        coef[4 * i] = rho0 + (a0 * decay - 1.0) * a4
        coef[4 * i + 1] = a0 * a0 * a4 * decay
        coef[4 * i + 2] = -a0 * a4 * decay
        coef[4 * i + 3] = a4


@njit(cache=True)
def _signals(p, coef, t, sig):
    off, vel, radius, omega = TRAJ, TRAJ + 6, p[TRAJ + 12], p[TRAJ + 13]
    wt = omega * t
    sw, cw = math.sin(wt), math.cos(wt)
    for i in range(6):
        sig[i] = p[off + i] + p[vel + i] * t
        sig[6 + i] = p[vel + i]
        sig[12 + i] = 0.0
    sig[0] += radius * sw
    sig[1] += radius * cw
    sig[6] += radius * omega * cw
    sig[7] -= radius * omega * sw
    sig[12] = -radius * omega * omega * sw
    sig[13] = -radius * omega * omega * cw
    finite = p[ENV + 30] > 0.5
    for i in range(6):
        rho0, rinf, k, tf = p[ENV + i], p[ENV + 6 + i], p[ENV + 12 + i], p[ENV + 18 + i]
        if finite:
            if t <= tf:
                w = math.pi / (2.0 * tf)
                x = math.pi * t / (2.0 * tf)
                s, c, ex = math.sin(x), math.cos(x), math.exp(-k * t)
                a1, a2, a3, a4 = coef[4 * i], coef[4 * i + 1], coef[4 * i + 2], coef[4 * i + 3]
                sig[18 + i] = a1 + a2 * s + a3 * c + a4 * ex
                sig[24 + i] = a2 * w * c - a3 * w * s - k * a4 * ex
                sig[30 + i] = -a2 * w * w * s - a3 * w * w * c + k * k * a4 * ex
            else:
                sig[18 + i], sig[24 + i], sig[30 + i] = rinf, 0.0, 0.0
        else:
            ex = (rho0 - rinf) * math.exp(-k * t)
            sig[18 + i], sig[24 + i], sig[30 + i] = ex + rinf, -k * ex, k * k * ex
    keep0, keep1 = 1.0, 1.0  # each slot's k; composed per thruster as 1 − Π (1 − k_j), as the library does
    for slot in range(2):
        f = FAULT + slot
        thr, onset, sev, ramp = p[f], p[f + 2], p[f + 4], p[f + 6]
        amp, wr, wh, on_t, off_t, perm = p[f + 8], p[f + 10], p[f + 12], p[f + 14], p[f + 16], p[f + 18]
        tau = t - onset
        level = sev * (min(max(tau / ramp, 0.0), 1.0) if ramp > 0 else 1.0)
        ripple = amp * (math.sin(wr * tau) if tau < ramp else math.sin(wh * (tau - ramp)))
        period = on_t + off_t
        on = (off_t <= 0) or (max(tau, 0.0) % (period if period > 0 else 1.0) < on_t) or (t >= perm)
        k_slot = min(max(level + ripple, 0.0), 1.0) if (on and tau >= 0) else 0.0
        if slot == 0:
            keep0 = k_slot
        else:
            keep1 = k_slot
    t0, t1 = int(p[FAULT]), int(p[FAULT + 1])
    for j in range(8):
        a = 1.0 - (keep0 if j == t0 else 0.0)
        b = 1.0 - (keep1 if j == t1 else 0.0)
        sig[36 + j] = 1.0 - a * b
    A, w, phase, heading = p[CUR], p[CUR + 1], p[CUR + 2], p[CUR + 3]
    speed = A * math.sin(w * t + phase) + A
    accel = A * w * math.cos(w * t + phase)
    ch, sh = math.cos(heading), math.sin(heading)
    sig[44], sig[45], sig[46] = speed * ch, speed * sh, 0.0
    sig[47], sig[48], sig[49] = accel * ch, accel * sh, 0.0


# ---------------------------------------------------------------- the vector field


@njit(cache=True)
def _passive(p, v, cphi, sphi, cth, sth, nu, nuc, nucd, nur, out):
    """M_A ν̇_c − C_RB(ν)ν − C_A(ν_r)ν_r − D(ν_r)ν_r − g(η) (docs/model.md §2) into out (6,)."""
    m = p[v]
    mrb = (m, m, m, p[v + 1], p[v + 2], p[v + 3])
    for i in range(6):
        nur[i] = nu[i] - nuc[i]
    a0, a1, a2 = m * nu[0], m * nu[1], m * nu[2]
    b0, b1, b2 = mrb[3] * nu[3], mrb[4] * nu[4], mrb[5] * nu[5]
    crb = (nu[4] * a2 - nu[5] * a1, nu[5] * a0 - nu[3] * a2, nu[3] * a1 - nu[4] * a0,
           nu[1] * a2 - nu[2] * a1 + nu[4] * b2 - nu[5] * b1,
           nu[2] * a0 - nu[0] * a2 + nu[5] * b0 - nu[3] * b2,
           nu[0] * a1 - nu[1] * a0 + nu[3] * b1 - nu[4] * b0)
    MA = v + 4
    a0, a1, a2 = p[MA] * nur[0], p[MA + 1] * nur[1], p[MA + 2] * nur[2]
    b0, b1, b2 = p[MA + 3] * nur[3], p[MA + 4] * nur[4], p[MA + 5] * nur[5]
    ca = (nur[4] * a2 - nur[5] * a1, nur[5] * a0 - nur[3] * a2, nur[3] * a1 - nur[4] * a0,
          nur[1] * a2 - nur[2] * a1 + nur[4] * b2 - nur[5] * b1,
          nur[2] * a0 - nur[0] * a2 + nur[5] * b0 - nur[3] * b2,
          nur[0] * a1 - nur[1] * a0 + nur[3] * b1 - nur[4] * b0)
    moment = p[v + 22] * m * p[v + 23]
    g = (0.0, 0.0, 0.0, moment * cth * sphi, moment * sth, 0.0)
    for i in range(6):
        damp = (p[v + 10 + i] + p[v + 16 + i] * abs(nur[i])) * nur[i]
        out[i] = p[MA + i] * nucd[i] - crb[i] - ca[i] - damp - g[i]


@njit(cache=True)
def _attitude(eta):
    """cos φ, sin φ, cos θ, sin θ, R(Θ) and T(Θ) (Fossen 2021, eqs 2.18, 2.41) as tuples."""
    cphi, sphi = math.cos(eta[3]), math.sin(eta[3])
    cth, sth = math.cos(eta[4]), math.sin(eta[4])
    cpsi, spsi = math.cos(eta[5]), math.sin(eta[5])
    R = ((cpsi * cth, -spsi * cphi + cpsi * sth * sphi, spsi * sphi + cpsi * cphi * sth),
         (spsi * cth, cpsi * cphi + sphi * sth * spsi, -cpsi * sphi + sth * spsi * cphi),
         (-sth, cth * sphi, cth * cphi))
    tth = sth / cth
    T = ((1.0, sphi * tth, cphi * tth), (0.0, cphi, -sphi), (0.0, sphi / cth, cphi / cth))
    return cphi, sphi, cth, sth, R, T


@njit(cache=True)
def _rhs(p, gn, m0, lo, hi, sig, x, za, dx, u, uc, stage, wk):
    """ẋ (24: η̇, ν̇, ż_D, s) into dx; u, u_c into u, uc; stage = (e, ρ, ε, r) (24); wk: workspace (96)."""
    eta, nu = x[0:6], x[6:12]
    cphi, sphi, cth, sth, R, T = _attitude(eta)
    tth = sth / cth
    Ti = ((1.0, 0.0, -sth), (0.0, cphi, cth * sphi), (0.0, -sphi, cth * cphi))
    eta_dot = wk[0:6]
    jdn = wk[6:12]
    for i in range(3):
        eta_dot[i] = R[i][0] * nu[0] + R[i][1] * nu[1] + R[i][2] * nu[2]
        eta_dot[3 + i] = T[i][0] * nu[3] + T[i][1] * nu[4] + T[i][2] * nu[5]
    q, r_ = nu[4], nu[5]
    phi_dot, theta_dot = eta_dot[3], eta_dot[4]
    a = sphi * q + cphi * r_
    b = cphi * q - sphi * r_
    wx = (nu[4] * nu[2] - nu[5] * nu[1], nu[5] * nu[0] - nu[3] * nu[2], nu[3] * nu[1] - nu[4] * nu[0])
    for i in range(3):
        jdn[i] = R[i][0] * wx[0] + R[i][1] * wx[1] + R[i][2] * wx[2]
    jdn[3] = phi_dot * (b * tth) + theta_dot * (a / cth**2)
    jdn[4] = phi_dot * (-sphi * q - cphi * r_)
    jdn[5] = phi_dot * (b / cth) + theta_dot * (a * tth / cth)
    # nominal drift G of (20)
    zero = wk[84:90]
    zero[:] = 0.0
    nur = wk[90:96]
    pas = wk[12:18]
    _passive(p, NOMINAL, cphi, sphi, cth, sth, nu, zero, zero, nur, pas)
    G = wk[18:24]
    for i in range(6):
        pas[i] /= m0[i]
    for i in range(3):
        G[i] = jdn[i] + (R[i][0] * pas[0] + R[i][1] * pas[1] + R[i][2] * pas[2]) - sig[12 + i]
        G[3 + i] = jdn[3 + i] + (T[i][0] * pas[3] + T[i][1] * pas[4] + T[i][2] * pas[5]) - sig[15 + i]
    # the transformed error (16)-(18) of the clamped error, the observer (24) and the law (25)
    w = wk[24:30]
    s = wk[30:36]
    rr = wk[36:42]
    Vr = wk[42:48]
    for i in range(6):
        lam, K1, K2, K4, P = gn[0, i], gn[1, i], gn[2, i], gn[4, i], gn[5, i]
        rho, rd, rdd = sig[18 + i], sig[24 + i], sig[30 + i]
        e = eta[i] - sig[i]
        e_dot = eta_dot[i] - sig[6 + i]
        width = hi[i] - lo[i]
        zc = min(max(e / rho, lo[i] + CLAMP_MARGIN * width), hi[i] - CLAMP_MARGIN * width)
        ec = zc * rho
        z = ec / rho
        A_, B_ = z - lo[i], hi[i] - z
        dS = 0.5 * (1.0 / A_ + 1.0 / B_)
        d2S = 0.5 * (-1.0 / A_**2 + 1.0 / B_**2)
        rel = e_dot - ec * rd / rho
        r = dS / rho
        r_dot = d2S * (rel / rho) / rho - dS * rd / rho**2
        eps = 0.5 * (math.log(A_) - math.log(B_))
        eps_dot = r * rel
        si = lam * eps + eps_dot
        V = lam * eps_dot + r_dot * rel - r * ((e_dot * rd + ec * rdd) / rho - ec * rd**2 / rho**2)
        D_hat = x[12 + i] + K1 * si + P * x[18 + i]
        aux = K4 * za[i] if p[AUX] > 0.5 else 0.0
        w[i] = -V / r - G[i] - K2 * si - aux - D_hat
        s[i], rr[i], Vr[i] = si, r, V / r
        stage[i], stage[6 + i], stage[12 + i], stage[18 + i] = e, rho, eps, r
    # u = B₀⁺ M₀ J⁻¹ w
    y = wk[48:54]
    for i in range(3):
        y[i] = m0[i] * (R[0][i] * w[0] + R[1][i] * w[1] + R[2][i] * w[2])
        y[3 + i] = m0[3 + i] * (Ti[i][0] * w[3] + Ti[i][1] * w[4] + Ti[i][2] * w[5])
    for j in range(8):
        acc = 0.0
        for i in range(6):
            acc += p[B0P + 6 * j + i] * y[i]
        u[j] = acc
        lim = p[UMAX + j]
        uc[j] = min(max(acc, -lim), lim)
    # H u_c, the observer's ż_D, the thrust with the faults
    bu = wk[54:60]
    tau = wk[60:66]
    for i in range(6):
        acc, acc2 = 0.0, 0.0
        for j in range(8):
            acc += p[B0 + 8 * i + j] * uc[j]
            acc2 += p[B0 + 8 * i + j] * ((1.0 - sig[36 + j]) * uc[j])
        bu[i] = acc / m0[i]
        tau[i] = acc2
    Hu = y  # y is no longer needed
    for i in range(3):
        Hu[i] = R[i][0] * bu[0] + R[i][1] * bu[1] + R[i][2] * bu[2]
        Hu[3 + i] = T[i][0] * bu[3] + T[i][1] * bu[4] + T[i][2] * bu[5]
    for k in range(6):
        K1, P = gn[1, k], gn[5, k]
        L = K1 * rr[k]
        dx[12 + k] = -L * x[12 + k] - L * (G[k] + Hu[k] + Vr[k] + K1 * s[k] + P * x[18 + k])
    # the true vehicle in the current
    lin = wk[66:69]
    vc, vcd = sig[44:47], sig[47:50]
    for i in range(3):
        lin[i] = R[0][i] * vc[0] + R[1][i] * vc[1] + R[2][i] * vc[2]
    nuc = wk[72:78]
    nucd = wk[78:84]
    cr = (nu[4] * lin[2] - nu[5] * lin[1], nu[5] * lin[0] - nu[3] * lin[2], nu[3] * lin[1] - nu[4] * lin[0])
    for i in range(3):
        nuc[i] = lin[i]
        nucd[i] = (R[0][i] * vcd[0] + R[1][i] * vcd[1] + R[2][i] * vcd[2]) - cr[i]
    nuc[3:] = 0.0
    nucd[3:] = 0.0
    _passive(p, TRUTH, cphi, sphi, cth, sth, nu, nuc, nucd, nur, pas)
    mt = p[TRUTH]
    mass = (mt, mt, mt, p[TRUTH + 1], p[TRUTH + 2], p[TRUTH + 3])
    for i in range(6):
        dx[i] = eta_dot[i]
        dx[6 + i] = (tau[i] + pas[i]) / (mass[i] + p[TRUTH + 4 + i])
        dx[18 + i] = s[i]


@njit(cache=True)
def _advance_aux(p, gn, m0, x, za, u, uc, dt):
    """(23), linearly implicit, with H, Δu, z_a at the step's start (docs/model.md §5)."""
    if p[AUX] < 0.5:
        return
    norm2 = 0.0
    for i in range(6):
        norm2 += za[i] * za[i]
    du = np.empty(8)
    du2 = 0.0
    for j in range(8):
        du[j] = u[j] - uc[j]
        du2 += du[j] * du[j]
    sigma = p[SIGMA]
    if du2 == 0.0:  # Δu = 0: H Δu = 0 and c = 0
        if norm2 >= sigma * sigma:
            for i in range(6):
                za[i] = za[i] / (1.0 + dt * gn[3, i])
        return
    _, _, _, _, R, T = _attitude(x[0:6])
    H = np.empty((6, 8))
    for j in range(8):
        c = np.empty(6)
        for i in range(6):
            c[i] = p[B0 + 8 * i + j] / m0[i]
        for i in range(3):
            H[i, j] = R[i][0] * c[0] + R[i][1] * c[1] + R[i][2] * c[2]
            H[3 + i, j] = T[i][0] * c[3] + T[i][1] * c[4] + T[i][2] * c[5]
    h2 = 0.0
    Hdu = np.empty(6)
    for i in range(6):
        acc = 0.0
        for j in range(8):
            h2 += H[i, j] * H[i, j]
            acc += H[i, j] * du[j]
        Hdu[i] = acc
    if norm2 >= sigma * sigma:
        c = h2 * du2 / (2.0 * norm2)
        for i in range(6):
            za[i] = (za[i] - dt * Hdu[i]) / (1.0 + dt * (gn[3, i] + c))
    elif p[AUX + 1] > 0.5:
        for i in range(6):
            za[i] = za[i] - dt * Hdu[i]


# ---------------------------------------------------------------- the rollout


@njit(cache=True)
def _one(p, gn, n_steps, out):
    dt = p[DT]
    coef = np.empty(24)
    _coefficients(p, coef)
    m0 = np.empty(6)
    mn = p[NOMINAL]
    for i in range(6):
        m0[i] = (mn if i < 3 else p[NOMINAL + i - 2]) + p[NOMINAL + 4 + i]
    sig0, sigh, sig1, sigq = np.empty(50), np.empty(50), np.empty(50), np.empty(50)
    _signals(p, coef, 0.0, sig0)
    lo, hi = np.empty(6), np.empty(6)
    x = np.empty(24)
    valid = True
    for i in range(6):
        e0 = p[ETA0 + i] - sig0[i]
        delta = p[ENV + 24 + i]
        lo[i], hi[i] = (-delta, 1.0) if e0 >= 0 else (-1.0, delta)
        z0 = e0 / sig0[18 + i]
        valid = valid and (z0 > lo[i]) and (z0 < hi[i])
        x[i], x[6 + i], x[18 + i] = p[ETA0 + i], p[NU0 + i], 0.0
    first_onset = math.inf
    for slot in range(2):
        if p[FAULT + 4 + slot] > 0:
            first_onset = min(first_onset, p[FAULT + 2 + slot])
    za = np.empty(6)
    for i in range(6):
        za[i] = 2.0 * p[SIGMA] / math.sqrt(6.0) if p[AUX] > 0.5 else 0.0
    dx, k2, k3, k4 = np.empty(24), np.empty(24), np.empty(24), np.empty(24)
    xs, acc = np.empty(24), np.empty(24)
    u, uc, u_, uc_ = np.empty(8), np.empty(8), np.empty(8), np.empty(8)
    stage, junk, wk = np.empty(24), np.empty(24), np.empty(96)
    # z_D(0) = −K₁ s(0): s(0) is ∂/∂t of ∫s, the last block of the derivative at the start
    x[12:18] = 0.0
    _rhs(p, gn, m0, lo, hi, sig0, x, za, dx, u, uc, stage, wk)
    for i in range(6):
        x[12 + i] = -gn[1, i] * dx[18 + i]
    m = np.zeros(len(out))
    alive = valid
    t_end = 0.0 if not valid else math.inf
    for step in range(n_steps if valid else 0):
        t = step * dt
        _signals(p, coef, t, sig0)
        _signals(p, coef, t + 0.5 * dt, sigh)
        _signals(p, coef, t + dt, sig1)
        _rhs(p, gn, m0, lo, hi, sig0, x, za, dx, u, uc, stage, wk)
        stiff = 0.0
        ratio = 0.0
        se2, sep2, suc2, sdu2, sat = 0.0, 0.0, 0.0, 0.0, False
        for i in range(6):
            stiff = max(stiff, stage[18 + i] * max(max(gn[1, i], gn[2, i]), gn[0, i]))
            z = stage[i] / stage[6 + i]
            ri = (z / hi[i] if hi[i] > 0 else math.inf) if z >= 0 else (z / lo[i] if lo[i] < 0 else math.inf)
            ratio = max(ratio, ri)
            se2 += stage[i] ** 2
            sep2 += stage[12 + i] ** 2
        for j in range(8):
            suc2 += uc[j] ** 2
            sdu2 += (u[j] - uc[j]) ** 2
            sat = sat or abs(u[j]) > p[UMAX + j]
        stiff *= dt
        m[0] = max(m[0], ratio)
        if t >= first_onset:
            m[1] = max(m[1], ratio)
        m[2] += dt * sep2
        m[3] += dt * se2
        m[4] += dt * suc2
        m[5] += dt * sdu2
        m[6] += 1.0
        m[7] += 1.0 if sat else 0.0
        n = N2 if stiff > STIFF2 else (N1 if stiff > STIFF1 else 1)
        m[8] += 1.0 if n > 1 else 0.0
        if n == 1:
            for i in range(24):
                xs[i] = x[i] + 0.5 * dt * dx[i]
            _rhs(p, gn, m0, lo, hi, sigh, xs, za, k2, u_, uc_, junk, wk)
            for i in range(24):
                xs[i] = x[i] + 0.5 * dt * k2[i]
            _rhs(p, gn, m0, lo, hi, sigh, xs, za, k3, u_, uc_, junk, wk)
            for i in range(24):
                xs[i] = x[i] + dt * k3[i]
            _rhs(p, gn, m0, lo, hi, sig1, xs, za, k4, u_, uc_, junk, wk)
            for i in range(24):
                xs[i] = x[i] + (dt / 6.0) * (dx[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        else:  # n RK4 steps of h = dt/n from x, the signals at the sub-stage times, z_a held
            h = dt / n
            xs[:] = x
            for j in range(n):
                tj = t + j * h
                _signals(p, coef, tj, sigq)
                _rhs(p, gn, m0, lo, hi, sigq, xs, za, k2, u_, uc_, junk, wk)
                for i in range(24):
                    acc[i] = k2[i]
                    k3[i] = xs[i] + 0.5 * h * k2[i]
                _signals(p, coef, tj + 0.5 * h, sigq)
                _rhs(p, gn, m0, lo, hi, sigq, k3, za, k2, u_, uc_, junk, wk)
                for i in range(24):
                    acc[i] += 2.0 * k2[i]
                    k3[i] = xs[i] + 0.5 * h * k2[i]
                _rhs(p, gn, m0, lo, hi, sigq, k3, za, k2, u_, uc_, junk, wk)
                for i in range(24):
                    acc[i] += 2.0 * k2[i]
                    k3[i] = xs[i] + h * k2[i]
                _signals(p, coef, tj + h, sigq)
                _rhs(p, gn, m0, lo, hi, sigq, k3, za, k2, u_, uc_, junk, wk)
                for i in range(24):
                    xs[i] = xs[i] + (h / 6.0) * (acc[i] + k2[i])
        # the end-of-rollout checks of §4 on the step's result; an ended rollout holds its state
        ok = True
        for i in range(24):
            ok = ok and math.isfinite(xs[i])
        if ok:
            for i in range(6):
                z = (xs[i] - sig1[i]) / sig1[18 + i]
                ok = ok and (z > lo[i]) and (z < hi[i])
            ok = ok and abs(xs[4]) < THETA_LIMIT
        if not ok:
            alive = False
            t_end = t + dt
            break
        _advance_aux(p, gn, m0, x, za, u, uc, dt)
        x[:] = xs
    m[9] = t_end
    m[10] = 1.0 if alive else 0.0
    out[:] = m


@njit(parallel=True, cache=True)
def rollouts(rows, gn, n_steps):
    """The metrics (``METRICS``, one row per scenario) of every scenario of ``rows`` (``flatten``)."""
    out = np.empty((rows.shape[0], len(METRICS)))
    for b in prange(rows.shape[0]):
        _one(rows[b], gn, n_steps, out[b])
    return out


def metrics_of(rollout) -> np.ndarray:
    """The library's values of ``METRICS`` from ``run_rollouts``' metrics and status."""
    mt, st = rollout.metrics, rollout.status
    cols = [mt.max_ratio, mt.max_ratio_after_onset, mt.int_epsilon2, mt.int_e2, mt.int_uc2, mt.int_du2, mt.n_valid,
            mt.saturated_steps, mt.substepped_steps, st.t_end, st.alive]
    return np.stack([np.asarray(c, np.float64) for c in cols], axis=1)
