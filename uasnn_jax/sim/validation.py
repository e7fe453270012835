"""Input checks, run on concrete arrays before tracing (inside jit/vmap/grad they are skipped).

Every message names the field, the axis or thruster, and the bound it broke.
Batched inputs (leading batch axes) are checked element by element.
"""

from __future__ import annotations

import math

import jax
import numpy as np

from .._pytree import is_concrete
from ..program_store import stored_jit
from ..control.envelope import band, finite_time_coefficients
from ..control.trajectory import desired_pose
from ..physics.kinematics import AXES
from ..physics.thrusters import N_THRUSTERS

SINGULAR_MARGIN = 0.01  # |θ| ≥ π/2 − 0.01 counts as the Euler singularity (docs/model.md §4)


def check_choice(name, value, choices):
    if value not in choices:
        raise ValueError(f"{name}: unknown value {value!r}; choose one of {sorted(choices)}")


def check_faulty_thruster(index):
    """A thruster index is an integer 0 … 7 (thrusters 1–8), not a float that would be truncated."""
    if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not 0 <= index < N_THRUSTERS:
        raise ValueError(f"faulty_thruster: must be an integer 0 ≤ index ≤ {N_THRUSTERS - 1} "
                         f"(thrusters 1–{N_THRUSTERS}, 0-based), got {index!r}")


def _where(mask, batch_ndim):
    """A readable location of the first failing element: 'scenario 3, axis y'."""
    idx = np.argwhere(mask)[0]
    parts = []
    if batch_ndim:
        parts.append("scenario " + ",".join(str(i) for i in idx[:batch_ndim]))
    return idx, parts


def _check(name, value, ok, bound, batch_ndim=0, labels=None):
    value = np.asarray(value, dtype=float)
    ok = np.broadcast_to(np.asarray(ok), value.shape)
    if ok.all():
        return
    idx, parts = _where(~ok, batch_ndim)
    if value.ndim > batch_ndim:
        i = int(idx[-1])
        parts.append(f"{'axis' if labels is AXES else 'index'} {labels[i] if labels else i}")
    where = f" ({', '.join(parts)})" if parts else ""
    raise ValueError(f"{name}{where}: {value[tuple(idx)]:.6g} violates {bound}")


def _shape(name, value, trailing, batch_shape):
    shape = np.shape(value)
    if tuple(shape) != tuple(batch_shape) + tuple(trailing):
        raise ValueError(f"{name}: shape {tuple(shape)}, expected {tuple(batch_shape) + tuple(trailing)}")


def _finite(prefix, tree, allow_inf=()):
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    for path, leaf in flat:
        name = prefix + jax.tree_util.keystr(path)
        arr = np.asarray(leaf, dtype=float)
        bad = np.isnan(arr) if any(a in name for a in allow_inf) else ~np.isfinite(arr)
        if bad.any():
            raise ValueError(f"{name}: non-finite value {arr[bad].ravel()[0]} (must be a finite number)")


def check_gains(gains, batch=None):
    """A controller's parameters (``Controller``; TSPPC's ``Gains``: λ, P, K₁, K₂, K₃ > 0 and K₄ ≥ 0):
    finite, per-axis 6-vectors, > 0 (≥ 0 for the law's ``NONNEGATIVE``). ``batch``: the batch size of a
    ``simulate_batch`` call, where the parameters are either one set shared by the batch (every field
    (6,)) or one set per scenario (every field (batch, 6))."""
    names = gains.parameter_names()
    if batch is not None:
        shapes = {name: tuple(np.shape(getattr(gains, name))) for name in names}
        first = shapes[names[0]]
        if not (all(s == (6,) for s in shapes.values()) or all(s == (batch, 6) for s in shapes.values())):
            name = next(n for n in names if shapes[n] not in ((6,), (batch, 6)) or shapes[n] != first)
            raise ValueError(f"gains.{name}: shape {shapes[name]}; a batch of {batch} scenarios takes one gain set "
                             f"shared by all (every field (6,)) or one per scenario (every field ({batch}, 6))")
    if not is_concrete(gains):
        return
    _finite("gains", gains)
    for name in names:
        value = np.asarray(getattr(gains, name))
        if value.shape[-1:] != (6,):
            raise ValueError(f"gains.{name}: shape {value.shape}, expected (6,) per axis")
        strict = name not in gains.NONNEGATIVE
        _check(f"gains.{name}", value, value > 0 if strict else value >= 0,
               "> 0" if strict else "≥ 0", value.ndim - 1, AXES)


@stored_jit
def _desired_pose_at_start(trajectory):
    """η_d(0) of a flat batch of trajectories, compiled: run eagerly, the vmap dispatches its
    operations one by one, the larger part of ``check_scenario``."""
    return jax.vmap(lambda tr: desired_pose(tr, 0.0 * tr.omega))(trajectory)


@jax.jit
def _a4(envelope):
    """a₄ of (6) per axis, compiled for the reason of ``_desired_pose_at_start`` (a program this small
    compiles faster than the store loads one)."""
    return finite_time_coefficients(envelope.rho0, envelope.rho_inf, envelope.k, envelope.tf)[3]


_band_at_start = jax.jit(band)  # (lo, hi) of (4) at the start, compiled as ``_a4`` is


def check_scenario(sc):
    """Every bound of docs/model.md §2–§4 that a scenario must respect before a rollout."""
    if not is_concrete(sc):
        return
    with jax.ensure_compile_time_eval():  # concrete even when called while tracing
        _check_scenario(sc)


def _check_scenario(sc):
    batch = np.shape(sc.eta0)[:-1]
    nb = len(batch)
    _check_shapes(sc, batch)
    _check_scalars(sc, nb)
    _check_envelope(sc.envelope, nb)
    _check_fault(sc.fault, nb)
    _check_start(sc, nb)


def _check_shapes(sc, batch):
    _finite("scenario", sc, allow_inf=("permanent_after",))
    for name, trailing in (("eta0", (6,)), ("nu0", (6,)), ("B0", (6, 8)), ("u_max", (8,)),
                           ("dt", ()), ("sigma", ()), ("aux_enabled", ()), ("aux_variant", ())):
        _shape(name, getattr(sc, name), trailing, batch)
    for name in ("rho0", "rho_inf", "k", "tf", "delta"):
        _shape(f"envelope.{name}", getattr(sc.envelope, name), (6,), batch)
    if sc.n_steps < 1:
        raise ValueError(f"n_steps: must be ≥ 1 (duration ≥ dt), got {sc.n_steps}")


def _check_scalars(sc, nb):
    _check("dt", sc.dt, np.asarray(sc.dt) > 0, "dt > 0", nb)
    _check("u_max", sc.u_max, np.asarray(sc.u_max) > 0, "u_max > 0", nb)
    _check("sigma", sc.sigma, np.asarray(sc.sigma) > 0, "σ > 0", nb)
    for vname in ("truth", "nominal"):
        v = getattr(sc, vname)
        for field in ("mass", "inertia", "added_mass", "damping_linear", "damping_quadratic", "bg", "gravity"):
            value = np.asarray(getattr(v, field))
            _check(f"{vname}.{field}", value, value > 0, "> 0", nb)
    cur = sc.current
    _check("current.amplitude", cur.amplitude, np.asarray(cur.amplitude) >= 0, "A ≥ 0", nb)
    _check("current.omega", cur.omega, np.asarray(cur.omega) >= 0, "ω ≥ 0", nb)


def _check_envelope(env, nb):
    rho0, rho_inf = np.asarray(env.rho0), np.asarray(env.rho_inf)
    _check("envelope.rho0", rho0, rho0 > 0, "ρ₀ > 0", nb, AXES)
    _check("envelope.rho_inf", rho_inf, rho_inf > 0, "ρ_∞ > 0", nb, AXES)
    _check("envelope.rho_inf", rho_inf, rho_inf < rho0, "ρ_∞ < ρ₀", nb, AXES)
    _check("envelope.k", env.k, np.asarray(env.k) > 0, "k > 0", nb, AXES)
    _check("envelope.tf", env.tf, np.asarray(env.tf) > 0, "t_f > 0", nb, AXES)
    delta = np.asarray(env.delta)
    _check("envelope.delta", delta, (delta >= 0) & (delta <= 1), "0 ≤ δ ≤ 1", nb, AXES)
    a4 = np.asarray(_a4(env))
    _check("envelope (a₄ of (6))", a4, np.isfinite(a4) & (a4 > 0), "a₄ > 0 (k t_f too small)", nb, AXES)


def _check_fault(fault, nb):
    thr = np.asarray(fault.thruster)
    _check("fault.thruster", thr, (thr >= 0) & (thr < 8), "0 ≤ index ≤ 7 (thrusters 1–8)", nb)
    sev = np.asarray(fault.severity)
    _check("fault.severity", sev, (sev >= 0) & (sev <= 1), "0 ≤ k ≤ 1", nb)
    _check("fault.ramp", fault.ramp, np.asarray(fault.ramp) >= 0, "ramp ≥ 0", nb)
    _check("fault.on_time", fault.on_time, np.asarray(fault.on_time) > 0, "on_time > 0", nb)
    _check("fault.off_time", fault.off_time, np.asarray(fault.off_time) >= 0, "off_time ≥ 0", nb)


def _check_start(sc, nb):
    """The start clear of the Euler singularity, and e(0) inside the open band of (4) on every axis."""
    eta0 = np.asarray(sc.eta0, dtype=float)
    theta0 = eta0[..., 4]
    _check("eta0[θ]", theta0, np.abs(theta0) < math.pi / 2 - SINGULAR_MARGIN,
           f"|θ| < π/2 − {SINGULAR_MARGIN} (Euler singularity)", nb)
    traj_flat = jax.tree_util.tree_map(lambda x: np.reshape(x, (-1,) + np.shape(x)[nb:]), sc.trajectory)
    eta_d0 = np.asarray(_desired_pose_at_start(traj_flat)).reshape(eta0.shape)
    e0 = eta0 - eta_d0
    rho0, delta = np.asarray(sc.envelope.rho0), np.asarray(sc.envelope.delta)
    z0 = e0 / rho0
    lo, hi = (np.asarray(v) for v in _band_at_start(sc.envelope, e0))
    singular = (e0 == 0) & (delta == 0)
    outside = ~((z0 > lo) & (z0 < hi)) & ~singular
    if not (singular | outside).any():
        return
    idx = tuple(np.argwhere(singular | outside)[0][:nb])  # every bad axis of the first bad scenario
    problems = []
    for i in range(6):
        if singular[idx + (i,)]:
            problems.append(f"axis {AXES[i]}: e(0) = 0 with δ = 0 makes ε(0) infinite "
                            "(the paper's Remark 2); choose δ > 0 or a non-zero initial error")
        elif outside[idx + (i,)]:
            problems.append(
                f"axis {AXES[i]}: e(0)/ρ₀ = {z0[idx + (i,)]:.4g} is outside the open band "
                f"({lo[idx + (i,)]:g}, {hi[idx + (i,)]:g}) of (4) (|e(0)| must be below ρ₀ = "
                f"{rho0[idx + (i,)]:g})")
    where = f" (scenario {','.join(map(str, idx))})" if nb else ""
    raise ValueError(f"initial error{where}: " + "; ".join(problems))
