"""Studies: the paper's Section V, the Monte Carlo study and falsification, as typed results (no files)."""

from .montecarlo import (RESOLVE_FACTOR, TAXONOMY, Flight, MonteCarloResult, default_flights, first_onset, outcome, run_montecarlo,
                         study_statistics)
from .paper import Case, CaseRun, PaperResult, run_paper
from .falsify import (ascend, cmaes_search, fault_type_spec, floor_draws, flown_verdicts, fly_draws, frontier, gradient_search, random_search,
                      random_search_paired, run_falsification, run_frontier, soft_robustness, summarise)

__all__ = ["RESOLVE_FACTOR", "TAXONOMY", "first_onset", "outcome", "Flight", "MonteCarloResult", "default_flights", "run_montecarlo", "study_statistics", "Case", "CaseRun",
           "PaperResult", "run_paper", "ascend", "cmaes_search", "fault_type_spec", "floor_draws", "flown_verdicts", "fly_draws", "frontier",
           "gradient_search", "random_search", "random_search_paired", "run_falsification", "run_frontier",
           "soft_robustness", "summarise"]
