"""The eager checks a rollout runs on concrete inputs before anything is traced: one clear
``ValueError`` naming the argument or field and its bound (docs/model.md §4).

``check_step_size`` refuses a dt at which RK4 is unstable for the loop linearised at its start;
``check_trace_memory`` refuses a recorded trace that would not fit the machine; ``check_batching``
checks the shapes ``simulate`` and ``simulate_batch`` expect.
"""

from __future__ import annotations

import os
import warnings

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from .._pytree import is_concrete, replace
from ..backend import UNOPTIMISED
from ..program_store import stored_jit
from .batch import per_scenario_gains
from .closed_loop import closed_loop_rhs, initial_state, loop_constants, transformed_error
from .stepping import RK4_STABILITY_LIMIT


def _rk4_gain(z):
    """|R(z)| of classical RK4, R(z) = 1 + z + z²/2 + z³/6 + z⁴/24."""
    return np.abs(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24)


# the radius of a closed left half-disc inside RK4's stability region: R is a polynomial, so |R| on the
# half-disc is at most its maximum on the boundary (maximum modulus): on the imaginary segment
# |R(iy)|² = 1 − y⁶/72 + y⁸/576 ≤ 1 for y² ≤ 8, and on the arc max |R(r e^{iθ})| ≤ 1 up to r = 2.6156
# (a test checks both). A loop with ‖dt J‖_F ≤ this radius has every mode's |dt λ| within it, so no mode
# with Re λ < 0 is amplified and the eigenvalues need not be computed.
RK4_HALF_DISC = 2.6
CHECK_BATCH = 32  # scenarios per call of the start linearisation (one compilation for every batch size)


def _start_linearisation(sc, gains):
    """At t = 0, for a (CHECK_BATCH,)-batch of scenarios and their controllers: the controller's
    stiffness indicator (``Controller.stiffness``) and the Jacobian of the closed loop's vector field
    with respect to its integrated states (24 for TSPPC), the held state at its initial value."""
    def one(sc, gains):
        const = loop_constants(sc)
        x0, held = initial_state(sc, gains, const)
        t0 = jnp.zeros_like(sc.dt)
        _, out = closed_loop_rhs(t0, x0, held, sc, gains, const)
        stiff = gains.stiffness(sc.dt, out.law)
        flat, unravel = ravel_pytree(x0)
        field = lambda v: ravel_pytree(closed_loop_rhs(t0, unravel(v), held, sc, gains, const)[0])[0]
        return stiff, jax.jacfwd(field)(flat)
    return jax.vmap(one)(sc, gains)


# the start linearisation compiled twice. A batch of at most CHECK_BATCH scenarios (a command's or a
# study case's few) runs the program compiled at XLA's level 0: the user waits for its compilation,
# which level 0 halves, not for its one run. A larger batch runs the optimised program, whose run per
# scenario is a fraction of level 0's (results/backend_measurements.json, "start_linearisation"), so
# that the check stays a small part of a large batch's rollout. Their numbers agree to round-off.
_linearise_few = stored_jit(_start_linearisation, compiler_options=UNOPTIMISED)
_linearise_many = stored_jit(_start_linearisation)


def check_step_size(sc, gains):
    """Before a rollout (concrete inputs): refuse a dt at which RK4 is unstable for the loop
    linearised at its start — a mode with Re λ < 0 whose RK4 amplification |R(dt λ)| exceeds 1 —
    naming the largest stable step; warn when the start's stiffness indicator is already past
    RK4's limit (a verdict then needs a rerun at a smaller dt). The eigenvalues are computed only for
    the scenarios whose ‖dt J‖_F exceeds ``RK4_HALF_DISC`` (the others have none to refuse).
    docs/model.md §4."""
    if not is_concrete((sc, gains)):
        return
    batch = np.shape(sc.dt)
    n = int(np.prod(batch)) if batch else 1
    flat = jax.tree_util.tree_map(lambda x: np.reshape(np.asarray(x), (n,) + np.shape(x)[len(batch):]),
                                  replace(sc, n_steps=1))
    per_scenario = jax.tree_util.tree_map(lambda g: np.broadcast_to(np.asarray(g), (n, 6)), gains)
    linearise = _linearise_few if n <= CHECK_BATCH else _linearise_many
    pieces = []
    for lo in range(0, n, CHECK_BATCH):
        idx = np.minimum(np.arange(lo, lo + CHECK_BATCH), n - 1)
        rows = lambda tree: jax.tree_util.tree_map(lambda x: x[idx], tree)
        pieces.append(jax.device_get(linearise(rows(flat), rows(per_scenario))))
    stiff = np.concatenate([p[0] for p in pieces])[:n]
    jac = np.concatenate([p[1] for p in pieces])[:n]
    dt = np.reshape(np.asarray(sc.dt, float), (n,))
    if not (np.all(np.isfinite(jac)) and np.all(np.isfinite(stiff))):
        return  # non-finite inputs are the in-trace checks' business (the rollout is flagged invalid)
    wide = np.flatnonzero(dt * np.linalg.norm(jac, axis=(1, 2)) > RK4_HALF_DISC)
    lam = np.linalg.eigvals(jac[wide])  # (W, 24)
    bad = (lam.real < 0) & (_rk4_gain(dt[wide, None] * lam) > 1 + 1e-9)
    if bad.any():
        w, i = np.argwhere(bad)[0]
        b = wide[w]
        worst = lam[w][bad[w]]
        h = min(_largest_stable_step(l) for l in worst)
        where = f" (scenario {b})" if batch else ""
        raise ValueError(f"dt{where}: {dt[b]:g} s makes RK4 unstable at the start (a closed-loop mode λ = "
                         f"{lam[w, i]:.4g} 1/s has |R(dt λ)| = {_rk4_gain(dt[b] * lam[w, i]):.3g} > 1); "
                         f"use dt ≤ {h:.3g} s")
    if np.any(stiff > RK4_STABILITY_LIMIT):
        b = int(np.argmax(stiff))
        where = f" (scenario {b})" if batch else ""
        warnings.warn(f"the controller's stiffness indicator is {stiff[b]:.3g} at t = 0{where}, past RK4's "
                      f"limit {RK4_STABILITY_LIMIT:.4g}: the verdict may be a numerical artefact; rerun at a "
                      "smaller dt to check it", RuntimeWarning, stacklevel=3)


def _largest_stable_step(lam, iters=60):
    """The largest h with |R(h λ)| ≤ 1 (bisection; |R| grows past the boundary along the ray)."""
    lo, hi = 0.0, 1.0
    while _rk4_gain(hi * lam) <= 1:
        hi *= 2
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _rk4_gain(mid * lam) <= 1 else (lo, mid)
    return lo


TRACE_MEMORY_SHARE = 0.5  # a recorded trace may take at most this share of the machine's memory


def machine_memory() -> int:
    """Physical memory in bytes (0 where the platform does not say)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        return 0


def trace_numbers(scenario, controller) -> int:
    """Numbers per scenario and recorded sample of an ``Observation`` under ``controller``: the stage's
    outputs (its record included) and ε, t, η, ν, alive (shapes only; nothing is computed)."""
    batched = np.ndim(scenario.dt) > 0
    one = lambda tree, drop: jax.tree_util.tree_map(
        lambda x: jax.ShapeDtypeStruct(np.shape(x)[drop:], jnp.result_type(x)), tree)
    sc = one(scenario, 1 if batched else 0)
    ctrl = one(controller, 1 if batched and per_scenario_gains(controller) else 0)

    def stage(sc, ctrl):
        const = loop_constants(sc)
        x0, held = initial_state(sc, ctrl, const)
        out = closed_loop_rhs(jnp.zeros_like(sc.dt), x0, held, sc, ctrl, const)[1]
        return out, transformed_error(out, const)

    out = jax.eval_shape(stage, sc, ctrl)
    return sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(out)) + 1 + 6 + 6 + 1


def trace_bytes(scenario, controller, save_every=1) -> int:
    """Memory of the trace that ``simulate``/``simulate_batch`` would record, in bytes."""
    batch = int(np.prod(np.shape(scenario.dt))) if np.ndim(scenario.dt) else 1
    samples = scenario.n_steps // save_every
    itemsize = jnp.dtype(jnp.asarray(scenario.dt).dtype).itemsize
    return samples * batch * trace_numbers(scenario, controller) * itemsize


def check_trace_memory(scenario, controller, save_every, metrics_only):
    """Refuse a recorded trace above TRACE_MEMORY_SHARE of the machine's memory, with the ways out."""
    limit = TRACE_MEMORY_SHARE * machine_memory()
    if metrics_only or not limit:
        return
    need = trace_bytes(scenario, controller, save_every)
    if need > limit:
        raise ValueError(f"trace: recording {scenario.n_steps // save_every} samples of "
                         f"{int(np.prod(np.shape(scenario.dt)) or 1)} scenario(s) needs {need / 2**30:.1f} GiB, above "
                         f"{TRACE_MEMORY_SHARE:.0%} of this machine's {machine_memory() / 2**30:.1f} GiB; record fewer "
                         "samples (save_every), only the metrics (metrics_only=True), or run a large batch in chunks "
                         "(sim.runner.run_rollouts)")


def check_batching(scenario, gains, batched: bool):
    """One scenario for ``simulate``, one leading batch axis for ``simulate_batch`` (also under
    jit/vmap: shapes are known while tracing), and a controller (``Controller``: ``Gains`` for TSPPC)."""
    from ..control.interface import Controller
    from .scenario import Scenario

    who = "simulate_batch" if batched else "simulate"
    if not isinstance(scenario, Scenario):
        raise ValueError(f"{who}: scenario must be a Scenario (paper_scenario, build_scenario, sample_scenarios), "
                         f"got {type(scenario).__name__}")
    if not isinstance(gains, Controller):
        raise ValueError(f"{who}: gains must be a controller (paper_gains(), load_gains(FILE), or a "
                         f"control.interface.Controller), got {type(gains).__name__}")
    shape = np.shape(scenario.dt)
    if batched and len(shape) != 1:
        raise ValueError(f"simulate_batch: expects a batch of scenarios with one leading axis (stack_scenarios, "
                         f"sample_scenarios); got {'one scenario' if not shape else f'batch shape {shape}'} "
                         "(use simulate for one scenario)")
    if not batched and shape:
        raise ValueError(f"simulate: expects one scenario; got a batch of shape {shape} (use simulate_batch with "
                         "shared gains, or jax.vmap(simulate) for per-scenario gains)")
    check_gains_arrays(gains, like=scenario.dt, who=who)


def check_gains_arrays(gains, like, who):
    """Every parameter an array (a list would be six pytree leaves, not one) of the scenario's float dtype."""
    dtype = jnp.result_type(like)
    for name in gains.parameter_names():
        value = getattr(gains, name)
        if not hasattr(value, "dtype"):
            raise TypeError(f"{who}: gains.{name} is a {type(value).__name__}, not an array; build gains with "
                            "make_gains(...) or pass jnp.asarray values")
        if jnp.result_type(value) != dtype:
            raise TypeError(f"{who}: gains.{name} is {jnp.result_type(value)} but the scenario is {dtype}; use "
                            f"gains of the scenario's dtype (e.g. paper_gains({dtype.name}))")
