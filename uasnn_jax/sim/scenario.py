"""Scenarios: everything a rollout needs besides the gains, as one pytree (docs/model.md §2–§6, §8).

``build_scenario`` is the one place a ``Scenario`` is assembled: ``paper_scenario`` calls it
directly and the Monte Carlo sampler calls it through ``jax.vmap``.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from .._pytree import pytree_dataclass, replace, stack_trees, static_field
from ..program_store import stored_jit
from ..control.controller import CONTROLLERS, SIGMA
from ..control.envelope import ENVELOPE_PRESETS, Envelope, paper_envelope
from ..control.trajectory import PAPER_TRAJECTORIES, Trajectory, desired_pose, paper_trajectory
from ..physics.current import FEASIBLE_AMPLITUDE, OceanCurrent, paper_current
from ..physics.thrusters import (FAULT_TYPES, N_THRUSTERS, PAPER_FAULT_PARAMETERS, U_MAX, FaultProfile, fault_profile,
                                 fault_slot, paper_fault_parameters, thruster_matrix)
from ..physics.vehicle import VehicleParams, nominal_vehicle, perturb

PAPER_MODEL_ERROR = 0.2  # Δ: the truth model is the nominal one × 1.2
# docs/model.md §3: both trajectories start from this initial error e(0) = η(0) − η_d(0)
PAPER_INITIAL_ERROR = (-1.5, -1.5, -1.5, 1.5, 1.5, 1.5)
PAPER_NU0 = (0.1, 0.0, -0.1, 0.0, 0.0, 0.0)
DT, DURATION = 0.01, 100.0
PPC_U_MAX = 85.0  # the TSPPC-vs-PPC comparison (Figs 16–17)
DEFAULT_CURRENT = FEASIBLE_AMPLITUDE  # every entry point's default: the paper's A = 2 m/s is beyond the thrusters
MAX_STEPS = 10**8  # a horizon beyond this is refused (it would run for days)


@pytree_dataclass
class Scenario:
    """One closed-loop experiment. ``n_steps`` is static (the scan length); the rest is data."""

    truth: VehicleParams  # the vehicle as it is (nominal × (1 + Δ))
    nominal: VehicleParams  # the controller's model
    B0: jnp.ndarray  # (6, 8) thruster allocation
    u_max: jnp.ndarray  # (8,) N
    trajectory: Trajectory
    envelope: Envelope
    current: OceanCurrent
    fault: FaultProfile
    eta0: jnp.ndarray  # (6,)
    nu0: jnp.ndarray  # (6,)
    sigma: jnp.ndarray  # () σ of (23)
    aux_enabled: jnp.ndarray  # () bool: the auxiliary system (23) on (TSPPC) or off (PPC, ablation)
    aux_variant: jnp.ndarray  # () bool: ż_a = −HΔu below σ (documented variant)
    dt: jnp.ndarray  # () s
    n_steps: int = static_field()


def build_scenario(*, trajectory: Trajectory, envelope: Envelope, current: OceanCurrent, fault: FaultProfile,
                   initial_error, n_steps: int, controller="tsppc", model_error=PAPER_MODEL_ERROR, u_max=U_MAX,
                   dt=DT, nu0=PAPER_NU0, sigma=SIGMA, eta0=None, dtype=None) -> Scenario:
    """A Scenario from its parts (pure jnp; ``vmap`` over every array argument).

    controller: a name of ``CONTROLLERS`` (static); it sets the envelope kind and the auxiliary
        system's flags. model_error: Δ, a scalar or a VehicleParams of relative errors.
    The start is η(0) = η_d(0) + initial_error unless ``eta0`` is given.
    """
    kind = CONTROLLERS[controller]
    dtype = dtype or jnp.result_type(float)
    f = lambda x: jnp.asarray(x, dtype=dtype)
    if eta0 is None:
        eta0 = desired_pose(trajectory, f(0.0)) + f(initial_error)
    nominal = nominal_vehicle(dtype)
    return Scenario(
        truth=perturb(nominal, model_error if isinstance(model_error, VehicleParams) else f(model_error)),
        nominal=nominal,
        B0=thruster_matrix(dtype=dtype),
        u_max=jnp.broadcast_to(f(u_max), (N_THRUSTERS,)),
        trajectory=trajectory,
        envelope=replace(envelope, finite_time=jnp.asarray(kind.finite_time)),
        current=current,
        fault=fault,
        eta0=f(eta0),
        nu0=f(nu0),
        sigma=f(sigma),
        aux_enabled=jnp.asarray(kind.aux_enabled),
        aux_variant=jnp.asarray(kind.aux_variant),
        dt=f(dt),
        n_steps=n_steps,
    )


def _as_number(name, value) -> float:
    """A finite Python, numpy or (concrete) jnp real scalar as a float; anything else is refused."""
    kind = np.asarray(value).dtype if np.ndim(value) == 0 and not isinstance(value, (str, bytes)) else None
    if kind is None or kind == bool or not (np.issubdtype(kind, np.floating) or np.issubdtype(kind, np.integer)):
        raise ValueError(f"{name}: must be a finite number, got {value!r}")
    number = float(np.asarray(value))
    if not math.isfinite(number):
        raise ValueError(f"{name}: must be a finite number, got {value!r}")
    return number


def n_steps_of(duration, dt) -> int:
    """duration / dt as an integer step count; refuses a duration that is not a whole number of
    steps (naming the nearest valid ones) and an absurd horizon."""
    dt, duration = _as_number("dt", dt), _as_number("duration", duration)
    if dt <= 0:
        raise ValueError(f"dt: must be > 0, got {dt}")
    if duration < dt:
        raise ValueError(f"duration: must be ≥ dt = {dt}, got {duration}")
    steps = duration / dt
    n = int(round(steps))
    if abs(steps - n) > 1e-6 * max(1.0, steps):
        lo, hi = math.floor(steps), math.ceil(steps)
        raise ValueError(f"duration: {duration} s is not a whole number of steps of dt = {dt} s "
                         f"({steps:.6g} steps); use {lo * dt:.10g} s or {hi * dt:.10g} s")
    if n > MAX_STEPS:
        raise ValueError(f"duration: {duration:g} s at dt = {dt:g} s is {n:.3g} steps, above the limit of "
                         f"{MAX_STEPS:.0e}; shorten the horizon or raise dt")
    return n


def paper_scenario(
    trajectory="straight",
    fault="incipient",
    envelope="table3",
    controller="tsppc",
    u_max=U_MAX,
    current_amplitude=DEFAULT_CURRENT,
    dt=DT,
    duration=DURATION,
    *,
    model_error=PAPER_MODEL_ERROR,
    faulty_thruster=0,
    initial_error=PAPER_INITIAL_ERROR,
    eta0=None,
    nu0=PAPER_NU0,
    sigma=SIGMA,
    dtype=None,
) -> Scenario:
    """A paper experiment (Section V) as a Scenario; every keyword is a docs/model.md default.

    controller: a name of ``CONTROLLERS``: "tsppc" (envelope (5), auxiliary system on), "ppc"
        (envelope (3), off), "tsppc_no_aux" (TSPPC without (23)), "tsppc_variant".
    current_amplitude: A in m/s; the default 0.25 is within the thrust budget, the paper's
        literal A = 2 is not (docs/model.md §2).
    The start is η_d(0) + initial_error (docs/model.md §3) unless ``eta0`` is given.
    """
    from .validation import check_choice, check_faulty_thruster, check_scenario

    check_choice("trajectory", trajectory, PAPER_TRAJECTORIES)
    check_choice("fault", fault, PAPER_FAULT_PARAMETERS)
    check_choice("envelope", envelope, ENVELOPE_PRESETS)
    check_choice("controller", controller, CONTROLLERS)
    check_faulty_thruster(faulty_thruster)
    n_steps = n_steps_of(duration, dt)
    dtype = dtype or jnp.result_type(float)
    parts = dict(trajectory=paper_trajectory(trajectory, dtype), envelope=paper_envelope(envelope, dtype=dtype),
                 fault_kind=FAULT_TYPES.index(fault), fault_parameters=paper_fault_parameters(fault),
                 # B₀ from ``thruster_matrix`` run op by op: compiled into the assembly, XLA would fuse r × d
                 # into multiply-adds, an ulp away from the eagerly built scenario
                 B0=thruster_matrix(dtype=dtype))
    numbers = dict(u_max=u_max, current_amplitude=current_amplitude, dt=dt, model_error=model_error,
                   faulty_thruster=faulty_thruster, initial_error=initial_error, eta0=eta0, nu0=nu0, sigma=sigma)
    scenario = _assemble_paper_scenario(parts, numbers, controller=controller, n_steps=n_steps, dtype=dtype)
    check_scenario(scenario)
    return scenario


@stored_jit(static_argnames=("controller", "n_steps", "dtype"))
def _assemble_paper_scenario(parts, numbers, *, controller, n_steps, dtype):
    """``paper_scenario``'s Scenario from its parts and numbers, as one compiled program: run eagerly, its
    few dozen jnp operations would each be dispatched (and, in a fresh process, compiled) as a program of
    its own. The trajectory, envelope, fault type and numbers are data, so every paper case of one
    controller and horizon shares the program."""
    n = numbers
    fault = fault_profile(fault_slot(parts["fault_kind"], n["faulty_thruster"], dtype=dtype, **parts["fault_parameters"]))
    scenario = build_scenario(
        trajectory=parts["trajectory"], envelope=parts["envelope"], current=paper_current(n["current_amplitude"], dtype),
        fault=fault, initial_error=n["initial_error"], n_steps=n_steps, controller=controller,
        model_error=n["model_error"], u_max=n["u_max"], dt=n["dt"], nu0=n["nu0"], sigma=n["sigma"], eta0=n["eta0"],
        dtype=dtype)
    return replace(scenario, B0=parts["B0"])


def stack_scenarios(scenarios):
    """A batched Scenario (leading axis) from a list of scenarios of the same shapes."""
    steps = {sc.n_steps for sc in scenarios}
    if len(steps) != 1:
        raise ValueError(f"stack_scenarios: all scenarios need the same n_steps, got {sorted(steps)}")
    return stack_trees(scenarios)


def with_envelope(scenarios, k, tf):
    """``scenarios`` (one or a batch) flown with the envelope's k and t_f of (5) given per axis (6 each,
    broadcast to every scenario) in place of their preset's: a tuned envelope."""
    env = scenarios.envelope
    k, tf = (jnp.broadcast_to(jnp.asarray(v, env.k.dtype), env.k.shape) for v in (k, tf))
    return replace(scenarios, envelope=replace(env, k=k, tf=tf))
