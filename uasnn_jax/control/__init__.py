"""Control: trajectories, envelopes, the error transformation, TSPPC/PPC, gains and (26)."""

from .controller import CONTROLLERS, SIGMA, ControllerKind
from .envelope import (ENVELOPE_PRESETS, Envelope, band, envelope, envelope_value, exponential_envelope,
                       finite_time_envelope, paper_envelope)
from .gains import PAPER_GAINS, Gains, make_gains, paper_gains, stack_gains
from .lyapunov import MU2, kappa1, kappa1_static, kappa2, kappa3
from .trajectory import PAPER_TRAJECTORIES, TRAJECTORY_TYPES, Trajectory, desired, paper_trajectory, spiral, straight_line

__all__ = ["CONTROLLERS", "SIGMA", "ControllerKind", "ENVELOPE_PRESETS", "Envelope", "band", "envelope",
           "envelope_value", "exponential_envelope", "finite_time_envelope", "paper_envelope", "PAPER_GAINS", "Gains",
           "make_gains", "paper_gains", "stack_gains", "MU2", "kappa1", "kappa1_static", "kappa2", "kappa3", "PAPER_TRAJECTORIES",
           "TRAJECTORY_TYPES", "Trajectory", "desired", "paper_trajectory", "spiral", "straight_line"]
