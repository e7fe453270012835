"""Simulation: scenarios and their validation, the closed loop, the step policy, the rollout scan,
batches and devices, sampling, and the chunked runner.

Modules, in the order a step flows through them: ``scenario`` (the data), ``validation`` and
``checks`` (refusals before compute), ``signals`` (time-only inputs, tabulated), ``closed_loop`` (the
vector field), ``integrator`` (RK4), ``stepping`` (how each step is taken: RK4, sub-stepped where
stiff), ``adjoint`` (that step's discrete adjoint), ``metrics`` and ``events`` (what a step records and
how a rollout ends), ``scan`` (the rollout), ``batch`` (structure-of-arrays batches, devices),
``rollout`` (``simulate``, ``simulate_batch``), ``sampling`` and ``runner`` (Monte Carlo batches).
"""

from .batch import batch_mesh
from .events import Status
from .metrics import SETTLE_BY, SETTLE_TOL, Metrics, envelope_ratio, initial_envelope_ratio
from .rollout import simulate, simulate_batch
from .runner import run_rollouts, take
from .sampling import SPEC_PRESETS, SamplerSpec, draw_parameters, sample_scenarios, scenario_of_draw
from .scan import Observation, Rollout
from .scenario import (DEFAULT_CURRENT, DT, DURATION, PAPER_INITIAL_ERROR, PPC_U_MAX, Scenario, build_scenario,
                       n_steps_of, paper_scenario, stack_scenarios, with_envelope)
from .validation import check_gains, check_scenario

__all__ = ["SETTLE_BY", "SETTLE_TOL", "Metrics", "Observation", "Rollout", "Status", "batch_mesh", "envelope_ratio",
           "initial_envelope_ratio", "simulate", "simulate_batch", "run_rollouts", "take", "SamplerSpec",
           "SPEC_PRESETS", "draw_parameters", "scenario_of_draw", "sample_scenarios", "DEFAULT_CURRENT", "DT",
           "DURATION", "PAPER_INITIAL_ERROR", "PPC_U_MAX", "Scenario", "build_scenario", "n_steps_of",
           "paper_scenario", "stack_scenarios", "with_envelope", "check_gains", "check_scenario"]
