"""Control: trajectories, envelopes, the error transformation, the controller interface, TSPPC/PPC and
its gains and (26), and the PID and sliding-mode baselines."""

from .controller import CONTROLLERS, SIGMA, ControllerKind
from .interface import Command, Controller, LawState, per_axis
from .laws import LAWS, law_name
from .pid import PID, pid_gains
from .sliding_mode import SlidingMode, smc_gains
from .envelope import (ENVELOPE_PRESETS, Envelope, band, envelope, envelope_value, exponential_envelope,
                       finite_time_envelope, paper_envelope)
from .gains import PAPER_GAINS, Gains, make_gains, paper_gains, stack_gains
from .lyapunov import MU2, kappa1, kappa1_static, kappa2, kappa3
from .trajectory import PAPER_TRAJECTORIES, TRAJECTORY_TYPES, Trajectory, desired, paper_trajectory, spiral, straight_line

__all__ = ["CONTROLLERS", "SIGMA", "ControllerKind", "Command", "Controller", "LawState", "per_axis", "LAWS",
           "law_name", "PID", "pid_gains", "SlidingMode", "smc_gains", "ENVELOPE_PRESETS", "Envelope", "band", "envelope",
           "envelope_value", "exponential_envelope", "finite_time_envelope", "paper_envelope", "PAPER_GAINS", "Gains",
           "make_gains", "paper_gains", "stack_gains", "MU2", "kappa1", "kappa1_static", "kappa2", "kappa3", "PAPER_TRAJECTORIES",
           "TRAJECTORY_TYPES", "Trajectory", "desired", "paper_trajectory", "spiral", "straight_line"]
