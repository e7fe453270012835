"""Simulation: scenarios, validation, the closed loop, RK4, the rollout, sampling, the runner."""

from .rollout import (SETTLE_BY, SETTLE_TOL, Metrics, Observation, Rollout, Status, batch_mesh, envelope_ratio,
                      initial_envelope_ratio, simulate, simulate_batch)
from .runner import run_rollouts, take
from .sampling import SPEC_PRESETS, SamplerSpec, draw_parameters, sample_scenarios, scenario_of_draw
from .scenario import (DEFAULT_CURRENT, DT, DURATION, PAPER_INITIAL_ERROR, PPC_U_MAX, Scenario, build_scenario,
                       n_steps_of, paper_scenario, stack_scenarios)
from .validation import check_gains, check_scenario

__all__ = ["SETTLE_BY", "SETTLE_TOL", "Metrics", "Observation", "Rollout", "Status", "batch_mesh", "envelope_ratio", "initial_envelope_ratio", "simulate",
           "simulate_batch", "run_rollouts", "take", "SamplerSpec", "SPEC_PRESETS", "draw_parameters", "scenario_of_draw",
           "sample_scenarios", "DEFAULT_CURRENT", "DT", "DURATION", "PAPER_INITIAL_ERROR", "PPC_U_MAX", "Scenario",
           "build_scenario", "n_steps_of", "paper_scenario", "stack_scenarios", "check_gains", "check_scenario"]
