"""uasnn_jax: a differentiable JAX simulator of an underwater acoustic sensor network node
under the fault-tolerant prescribed-performance controller (TSPPC) of Qin et al."""

from ._pytree import replace
from .controller import SIGMA
from .current import OceanCurrent, paper_current
from .envelope import Envelope, exponential_envelope, finite_time_envelope, paper_envelope
from .gains import Gains, make_gains, paper_gains
from .kinematics import AXES, kinematics, kinematics_inv
from .lyapunov import kappa1, kappa2, kappa3
from .rollout import Metrics, Observation, Rollout, Status, simulate, simulate_batch
from .scenario import Scenario, paper_scenario, stack_scenarios
from .summary import summarize
from .thrusters import (FaultProfile, abrupt_fault, fault_effectiveness, incipient_fault,
                        intermittent_fault, no_fault, thruster_matrix)
from .trajectory import Trajectory, spiral, straight_line
from .vehicle import VehicleParams, coriolis, nominal_vehicle, perturb

__version__ = "0.1.0"

__all__ = [
    "replace",
    "SIGMA",
    "OceanCurrent",
    "paper_current",
    "Envelope",
    "exponential_envelope",
    "finite_time_envelope",
    "paper_envelope",
    "Gains",
    "make_gains",
    "paper_gains",
    "AXES",
    "kinematics",
    "kinematics_inv",
    "kappa1",
    "kappa2",
    "kappa3",
    "Metrics",
    "Observation",
    "Rollout",
    "Status",
    "simulate",
    "simulate_batch",
    "Scenario",
    "paper_scenario",
    "stack_scenarios",
    "summarize",
    "FaultProfile",
    "abrupt_fault",
    "fault_effectiveness",
    "incipient_fault",
    "intermittent_fault",
    "no_fault",
    "thruster_matrix",
    "Trajectory",
    "spiral",
    "straight_line",
    "VehicleParams",
    "coriolis",
    "nominal_vehicle",
    "perturb",
]
