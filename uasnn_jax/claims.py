"""The paper's claims, each decided by a number from ``summarize`` (issue 3).

A verdict is "holds" or "fails"; the deciding number and the threshold travel with it.
"""

from __future__ import annotations

THRESHOLDS = {
    "steady_state_error": 0.01,  # Section V: steady-state tracking error < 0.01
    "settling_time": 20.0,  # Section V: convergence within 20 s
    "observer_relative_rms": 0.1,  # ‖D − D̂‖_rms / ‖D‖_rms after 20 s
    "aux_effect": 0.01,  # the auxiliary system changes ∫‖e‖² by more than 1 %
}


def _max(values):
    return None if any(v is None for v in values) else max(values)


def case_claims(s):
    """Per-case numbers and verdicts for the five per-case claims."""
    ran = not (s["violated"] or s["singular"] or s["diverged"])
    final = max(s["final_abs_error"])
    settle = _max(s["settling_time"])
    rel_obs = (s["observer_rms"] / s["disturbance_rms"]
               if s["observer_rms"] is not None and s["disturbance_rms"] else None)
    return {
        "envelope_kept": {"holds": ran and s["max_envelope_ratio"] < 1.0, "value": s["max_envelope_ratio"]},
        "steady_state_error": {"holds": ran and final < THRESHOLDS["steady_state_error"], "value": final},
        "settling_within_20s": {"holds": settle is not None and settle <= THRESHOLDS["settling_time"],
                                "value": settle},
        "no_overshoot": {"holds": ran and all(s["no_sign_change"]), "value": sum(not v for v in s["no_sign_change"])},
        "observer_small": {"holds": rel_obs is not None and rel_obs < THRESHOLDS["observer_relative_rms"],
                           "value": rel_obs},
    }


CLAIM_TEXT = {
    "envelope_kept": "tracking error inside the envelope at all times (max |e|/ρ < 1)",
    "steady_state_error": "steady-state error < 0.01 on every axis (max final |e|)",
    "settling_within_20s": "every axis settles below 0.01 within 20 s (max settling time, s)",
    "no_overshoot": "no overshoot: e never changes sign (axes that did)",
    "observer_small": "observer error small after 20 s (‖D − D̂‖/‖D‖ RMS < 0.1)",
}


def group_claims(summaries, label):
    """Every per-case claim over a group of cases: holds if it holds for every case; the
    deciding number is the worst case's."""
    rows = []
    per_case = [case_claims(s) for s in summaries]
    for key, text in CLAIM_TEXT.items():
        verdicts = [c[key] for c in per_case]
        values = [v["value"] for v in verdicts]
        worst = _max(values)  # every deciding number is "smaller is better"
        rows.append({"claim": text, "key": key, "setting": label,
                     "holds": all(v["holds"] for v in verdicts),
                     "cases_holding": sum(v["holds"] for v in verdicts), "cases": len(verdicts),
                     "deciding_value": worst})
    return rows


def comparison_claim(tsppc, ppc, label):
    """TSPPC better than PPC: smaller ∫‖e‖² dt (both runs over their valid parts)."""
    a, b = tsppc["int_e2"], ppc["int_e2"]
    complete = not tsppc["violated"] and not ppc["violated"]
    return {"claim": "TSPPC better than PPC under saturation (∫‖e‖² dt, TSPPC / PPC)",
            "key": "tsppc_beats_ppc", "setting": label, "holds": complete and a < b,
            "deciding_value": a / b if b else None}


def aux_claim(with_aux, without_aux, label):
    """The auxiliary system (23) contributes: it changes ∫‖e‖² dt by more than 1 %."""
    a, b = with_aux["int_e2"], without_aux["int_e2"]
    change = abs(a - b) / b if b else None
    return {"claim": "the auxiliary system (23) changes tracking (|Δ∫‖e‖²| / ∫‖e‖² > 1 %)",
            "key": "aux_contributes", "setting": label,
            "holds": change is not None and change > THRESHOLDS["aux_effect"], "deciding_value": change}
