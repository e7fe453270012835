"""Analysis: the one summary type, statistics, the paper's claims, the thrust budget (numpy)."""

from .budget import max_surge_force, minimax_thrust, steady_surge_force, sustainable_speed, thrust_budget
from .claims import CLAIM_TEXT, THRESHOLDS, Claim, aux_claim, case_verdicts, comparison_claim, group_claims
from .feasibility import feasibility, feasible_draws, sample_feasible, tracking_demand, worst_effectiveness_loss
from .statistics import (difference_interval, discordant_pairs_needed, mcnemar_exact, mcnemar_power, paired,
                         percentiles, rate, wilson_interval)
from .summary import Summary

__all__ = ["max_surge_force", "minimax_thrust", "feasibility", "feasible_draws", "sample_feasible", "tracking_demand", "worst_effectiveness_loss",
           "difference_interval", "steady_surge_force", "sustainable_speed", "thrust_budget", "CLAIM_TEXT",
           "THRESHOLDS", "Claim", "aux_claim", "case_verdicts", "comparison_claim", "group_claims", "mcnemar_exact",
           "mcnemar_power", "discordant_pairs_needed",
           "paired", "percentiles", "rate", "wilson_interval", "Summary"]
