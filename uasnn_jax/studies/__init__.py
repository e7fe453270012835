"""Studies: the paper's Section V and the Monte Carlo study, as typed results (no files)."""

from .montecarlo import (RESOLVE_FACTOR, TAXONOMY, Flight, MonteCarloResult, default_flights, first_onset, outcome, run_montecarlo,
                         study_statistics)
from .paper import Case, CaseRun, PaperResult, run_paper

__all__ = ["RESOLVE_FACTOR", "TAXONOMY", "first_onset", "outcome", "Flight", "MonteCarloResult", "default_flights", "run_montecarlo", "study_statistics", "Case", "CaseRun",
           "PaperResult", "run_paper"]
