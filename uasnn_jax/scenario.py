"""Scenarios: everything a rollout needs besides the gains, as one pytree (SPEC §2–§6, §8)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from ._pytree import pytree_dataclass, static_field
from .controller import SIGMA
from .current import OceanCurrent, paper_current
from .envelope import Envelope, paper_envelope
from .thrusters import PAPER_FAULTS, U_MAX, FaultProfile, N_THRUSTERS, thruster_matrix
from .trajectory import PAPER_TRAJECTORIES, Trajectory, desired_pose
from .vehicle import VehicleParams, nominal_vehicle, perturb

PAPER_MODEL_ERROR = 0.2  # Δ: the truth model is the nominal one × 1.2
# SPEC §3: both cases start from this initial error e(0) = η(0) − η_d(0)
PAPER_INITIAL_ERROR = (-1.5, -1.5, -1.5, 1.5, 1.5, 1.5)
PAPER_NU0 = (0.1, 0.0, -0.1, 0.0, 0.0, 0.0)
DT, DURATION = 0.01, 100.0
PPC_U_MAX = 85.0  # the TSPPC-vs-PPC comparison (Figs 16–17)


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
    aux_enabled: jnp.ndarray  # () 1.0: TSPPC's auxiliary system on; 0.0: off (PPC)
    aux_variant: jnp.ndarray  # () 1.0: ż_a = −HΔu below σ (documented variant)
    dt: jnp.ndarray  # () s
    n_steps: int = static_field()


def paper_scenario(
    trajectory="straight",
    fault="incipient",
    envelope="table3",
    controller="tsppc",
    u_max=U_MAX,
    current_amplitude=2.0,
    dt=DT,
    duration=DURATION,
    *,
    model_error=PAPER_MODEL_ERROR,
    faulty_thruster=0,
    initial_error=PAPER_INITIAL_ERROR,
    eta0=None,
    nu0=PAPER_NU0,
    sigma=SIGMA,
    aux="faithful",
    dtype=None,
) -> Scenario:
    """A paper experiment (Section V) as a Scenario; every keyword is a SPEC default.

    controller: "tsppc" (envelope (5), auxiliary system on) or "ppc" (envelope (3), off).
    aux: "faithful" (23), "variant" (ż_a = −HΔu below σ) or "off" (TSPPC without (23)).
    The start is η_d(0) + initial_error (SPEC §3) unless ``eta0`` is given.
    """
    from .validation import check_choice, check_scenario

    check_choice("trajectory", trajectory, PAPER_TRAJECTORIES)
    check_choice("fault", fault, PAPER_FAULTS)
    check_choice("controller", controller, ("tsppc", "ppc"))
    check_choice("aux", aux, ("faithful", "variant", "off"))
    for name, value in (("dt", dt), ("duration", duration)):
        if not (isinstance(value, (int, float)) and math.isfinite(value)):
            raise ValueError(f"{name}: must be a finite number, got {value!r}")
    if dt <= 0:
        raise ValueError(f"dt: must be > 0, got {dt}")
    if duration < dt:
        raise ValueError(f"duration: must be ≥ dt = {dt}, got {duration}")
    dtype = dtype or jnp.result_type(float)
    f = lambda x: jnp.asarray(x, dtype=dtype)
    traj = PAPER_TRAJECTORIES[trajectory](dtype)
    if eta0 is None:
        eta0 = desired_pose(traj, f(0.0)) + f(initial_error)
    nominal = nominal_vehicle(dtype)
    is_ppc = controller == "ppc"
    scenario = Scenario(
        truth=perturb(nominal, f(model_error)),
        nominal=nominal,
        B0=thruster_matrix(dtype=dtype),
        u_max=jnp.broadcast_to(f(u_max), (N_THRUSTERS,)),
        trajectory=traj,
        envelope=paper_envelope(envelope, finite_time=not is_ppc, dtype=dtype),
        current=paper_current(current_amplitude, dtype),
        fault=PAPER_FAULTS[fault](thruster=faulty_thruster, dtype=dtype),
        eta0=f(eta0),
        nu0=f(nu0),
        sigma=f(sigma),
        aux_enabled=f(0.0 if (is_ppc or aux == "off") else 1.0),
        aux_variant=f(1.0 if aux == "variant" else 0.0),
        dt=f(dt),
        n_steps=int(round(duration / dt)),
    )
    check_scenario(scenario)
    return scenario


def stack_scenarios(scenarios):
    """A batched Scenario (leading axis) from a list of scenarios of the same shapes."""
    steps = {sc.n_steps for sc in scenarios}
    if len(steps) != 1:
        raise ValueError(f"stack_scenarios: all scenarios need the same n_steps, got {sorted(steps)}")
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *scenarios)
