"""Gradient gain tuning of TSPPC under the Lyapunov conditions (26), on top of uasnn_jax."""

from .objective import ObjectiveWeights, objective, scenario_losses
from .params import Margins, RawParams, from_gains, initial_raw, to_gains
from .train import TuneConfig, train

__all__ = ["Margins", "RawParams", "to_gains", "from_gains", "initial_raw", "ObjectiveWeights", "objective",
           "scenario_losses", "TuneConfig", "train"]
