"""The paper's claims, each decided by numbers of a ``Summary``.

A verdict is "holds" or "fails"; the deciding number and the threshold travel with it.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..sim.metrics import SETTLE_BY, SETTLE_TOL
from .summary import Summary

THRESHOLDS = {
    "steady_state_error": SETTLE_TOL,  # Section V: steady-state tracking error < 0.01
    "settling_time": SETTLE_BY,  # Section V: convergence within 20 s
    "observer_relative_rms": 0.1,  # ‖D − D̂‖_rms / ‖D‖_rms after 20 s
    "aux_effect": 0.01,  # the auxiliary system changes ∫‖e‖² by more than 1 %
}

CLAIM_TEXT = {
    "envelope_kept": "tracking error inside the envelope at all times (max |e|/ρ < 1)",
    "steady_state_error": "steady-state error < 0.01 on every axis (max final |e|)",
    "settling_within_20s": "every axis settles below 0.01 within 20 s (max settling time, s)",
    "no_overshoot": "no overshoot: e never changes sign (axes that did)",
    "observer_small": "observer error small after 20 s (‖D − D̂‖/‖D‖ RMS < 0.1)",
    "tsppc_beats_ppc": "TSPPC better than PPC under saturation (∫‖e‖² dt, TSPPC / PPC)",
    "aux_contributes": "the auxiliary system (23) changes tracking (|Δ∫‖e‖²| / ∫‖e‖² > 1 %)",
}


@dataclasses.dataclass(frozen=True)
class Claim:
    key: str
    setting: str
    holds: bool
    deciding_value: float  # NaN where undefined
    cases: tuple  # the case names the verdict rests on
    cases_holding: int | None = None  # for group claims

    @property
    def text(self) -> str:
        return CLAIM_TEXT[self.key]


def case_verdicts(s: Summary) -> dict:
    """Per-case (verdicts, deciding numbers) of the five per-case claims, arrays over the rows."""
    ran = s.success
    final = np.max(np.asarray(s.metrics.final_abs_error, dtype=float), axis=1)
    settle = s.settling_time_max
    rel_obs = s.observer_relative
    with np.errstate(invalid="ignore"):
        return {
            "envelope_kept": (ran & (np.asarray(s.metrics.max_ratio) < 1.0), np.asarray(s.metrics.max_ratio, float)),
            "steady_state_error": (ran & (final < THRESHOLDS["steady_state_error"]), final),
            "settling_within_20s": (settle <= THRESHOLDS["settling_time"], settle),
            "no_overshoot": (ran & s.no_sign_change.all(axis=1), (~s.no_sign_change).sum(axis=1).astype(float)),
            "observer_small": (rel_obs < THRESHOLDS["observer_relative_rms"], rel_obs),
        }


def group_claims(s: Summary, names, setting) -> list:
    """Every per-case claim over a group of cases: holds if it holds for every case; the
    deciding number is the worst case's (every deciding number is "smaller is better"; NaN, an
    undefined number, is the worst)."""
    claims = []
    for key, (holds, value) in case_verdicts(s).items():
        worst = float("nan") if np.isnan(value).any() else float(np.max(value))
        claims.append(Claim(key, setting, bool(holds.all()), worst, tuple(names), int(holds.sum())))
    return claims


def comparison_claim(tsppc: Summary, ppc: Summary, names, setting) -> Claim:
    """TSPPC better than PPC: smaller ∫‖e‖² dt (both runs complete)."""
    a, b = float(tsppc.metrics.int_e2[0]), float(ppc.metrics.int_e2[0])
    complete = bool(tsppc.success[0] and ppc.success[0])
    return Claim("tsppc_beats_ppc", setting, complete and a < b, a / b if b else float("nan"), tuple(names))


def aux_claim(with_aux: Summary, without_aux: Summary, names, setting) -> Claim:
    """The auxiliary system (23) contributes: it changes ∫‖e‖² dt by more than 1 %."""
    a, b = float(with_aux.metrics.int_e2[0]), float(without_aux.metrics.int_e2[0])
    change = abs(a - b) / b if b else float("nan")
    return Claim("aux_contributes", setting, bool(change > THRESHOLDS["aux_effect"]), change, tuple(names))
