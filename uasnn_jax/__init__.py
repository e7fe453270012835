"""uasnn_jax: a differentiable JAX simulator of an underwater acoustic sensor network node
under the fault-tolerant prescribed-performance controller (TSPPC) of Qin et al.

Layers (each imports only from the ones before it): ``physics`` → ``control`` → ``sim`` →
``analysis`` → ``studies`` → ``output`` → ``cli``. The names below are the public API.
"""

from ._pytree import pytree_dataclass, replace, static_field
from .runtime import configure_compilation_cache, configure_cpu
from .analysis import Summary, summarize
from .control import (CONTROLLERS, SIGMA, Envelope, Gains, Trajectory, band, exponential_envelope,
                      finite_time_envelope, kappa1, kappa2, kappa3, make_gains, paper_envelope, paper_gains,
                      spiral, stack_gains, straight_line)
from .physics import (AXES, FAULT_TYPES, FaultProfile, OceanCurrent, VehicleParams, abrupt_fault, coriolis,
                      fault_effectiveness, fault_profile, fault_slot, incipient_fault, intermittent_fault,
                      kinematics, kinematics_inv, no_fault, nominal_vehicle, paper_current, paper_fault, perturb,
                      thruster_matrix)
from .sim import (Metrics, Observation, Rollout, SamplerSpec, Scenario, Status, build_scenario,
                  initial_envelope_ratio, paper_scenario, run_rollouts, sample_scenarios, simulate, simulate_batch,
                  stack_scenarios, take)

__version__ = "0.2.0"

__all__ = [
    "pytree_dataclass", "replace", "static_field", "configure_cpu", "configure_compilation_cache",
    "Summary", "summarize",
    "CONTROLLERS", "SIGMA", "Envelope", "Gains", "Trajectory", "band", "exponential_envelope",
    "finite_time_envelope", "kappa1", "kappa2", "kappa3", "make_gains", "paper_envelope", "paper_gains", "spiral",
    "stack_gains", "straight_line",
    "AXES", "FAULT_TYPES", "FaultProfile", "OceanCurrent", "VehicleParams", "abrupt_fault", "coriolis",
    "fault_effectiveness", "fault_profile", "fault_slot", "incipient_fault", "intermittent_fault", "kinematics",
    "kinematics_inv", "no_fault", "nominal_vehicle", "paper_current", "paper_fault", "perturb", "thruster_matrix",
    "Metrics", "Observation", "Rollout", "SamplerSpec", "Scenario", "Status", "build_scenario",
    "initial_envelope_ratio", "paper_scenario", "run_rollouts", "sample_scenarios", "simulate", "simulate_batch",
    "stack_scenarios", "take",
]
