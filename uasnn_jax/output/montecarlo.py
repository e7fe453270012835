"""Writer of the Monte Carlo study: metrics.npz, summary.json, spec.json, config.json, the figures."""

from __future__ import annotations

import numpy as np

from ..analysis.budget import thrust_budget
from ..physics.thrusters import FAULT_TYPES
from ..sim.scenario import paper_scenario
from ..studies.montecarlo import TAXONOMY, MonteCarloResult, first_onset, outcome, study_statistics
from . import plots
from .records import result_folder, with_provenance, write_json, write_npz_atomic, write_text_atomic as write_text

HISTOGRAMS = {"max_ratio": "max |e|/ρ", "saturation_fraction": "share of steps saturated",
              "observer_relative": "observer RMS / disturbance RMS (t ≥ 20 s)", "stiffness": "stiffness dt·r·max gain"}


def budget_limits(spec):
    """The thrust budget's sustainable current amplitudes at the spec's u_max (intact, k₁ = 0.6)."""
    budget = thrust_budget(paper_scenario("straight", "none", current_amplitude=1.0, duration=2 * spec.dt,
                                          dt=spec.dt), u_max_values=(spec.u_max,))
    return {f"budget limit (A, {l['u_max']:g} N, k₁ = {l['k_thruster1']:g})": l["sustainable_amplitude"]
            for l in budget["limits"]}


def flight_arrays(result: MonteCarloResult) -> dict:
    """The per-draw arrays of metrics.npz: ``param_*`` (the draws), the feasibility (``budget_margin``,
    ``budget_peak_time``, ``worst_k``) and, per flight, every Summary column, the ``outcome`` code
    (``TAXONOMY``) and the verdict check (``fine_success``: 1/0 where rerun at dt/5, −1 elsewhere),
    under ``LABEL/NAME`` (``flight_key``), so that no flight's column can overwrite another's."""
    arrays = {f"param_{k}": v for k, v in result.params.items()}
    arrays.update(result.feasibility)
    onset = first_onset(result.params)
    for label, s in result.summaries.items():
        res = result.resolutions[label]
        arrays.update({flight_key(label, k): v for k, v in s.columns().items()})
        arrays[flight_key(label, "outcome")] = outcome(s, result.feasibility["budget_margin"], onset,
                                                       res.unresolved(s.success), res.regardless(len(s))).astype(np.int8)
        fine = np.full(len(s), -1, np.int8)
        fine[res.rerun] = res.fine_success
        arrays[flight_key(label, "fine_success")] = fine
    return arrays


def flight_key(label, name) -> str:
    """The key of flight ``label``'s array ``name`` in metrics.npz (labels hold no "/")."""
    return f"{label}/{name}"


def flight_array(data, label, name):
    """Flight ``label``'s array ``name`` from a metrics.npz, in this layout or the earlier
    ``LABEL_NAME`` one; a KeyError names what is missing."""
    for key in (flight_key(label, name), f"{label}_{name}"):
        if key in data:
            return np.asarray(data[key])
    raise KeyError(f"{flight_key(label, name)} (flight {label!r} has no {name!r} array)")


def write_montecarlo(result: MonteCarloResult, out, config: dict, force=False):
    """The result folder, atomically (every file written, then renamed into place)."""
    stats = study_statistics(result)
    limits = budget_limits(result.spec)
    margin = result.feasibility["budget_margin"]
    within = margin >= 0
    with result_folder(out, force) as tmp:
        write_npz_atomic(tmp / "metrics.npz", **flight_arrays(result))
        write_json(tmp / "summary.json", {**stats, "wall_time_s": result.wall_time_s,
                                          "budget_amplitude_limits": limits,
                                          "fault_type_codes": dict(enumerate(FAULT_TYPES)),
                                          "outcome_codes": dict(enumerate(TAXONOMY))})
        write_json(tmp / "spec.json", result.spec.to_dict())
        write_json(tmp / "config.json", config)
        write_text(tmp / "report.md", with_provenance(render_report(stats, result), config))
        ok = {label: s.success for label, s in result.summaries.items()}
        plots.mc_histograms(tmp / "histograms.png",
                            {label: {k: s.columns()[k] for k in HISTOGRAMS} for label, s in result.summaries.items()},
                            HISTOGRAMS, f"Monte Carlo, n = {result.n} per flight")
        faulty = within & (result.params["fault_type"] != 0)
        plots.mc_success_map(tmp / "success_severity_onset.png", result.params["fault_onset"][faulty],
                             result.params["fault_severity"][faulty], {c: v[faulty] for c, v in ok.items()},
                             "fault onset (s)", "fault severity k",
                             "Success against fault severity × onset (within-budget draws with a fault)")
        plots.mc_success_curve(tmp / "success_margin.png", np.clip(margin, -1.0, None), ok,
                               "budget margin 1 − peak thrust share (clipped at −1)",
                               "Success against the thrust-budget margin", {"margin 0": 0.0})
        plots.mc_success_curve(tmp / "success_current.png", result.params["current_amplitude"], ok,
                               "current amplitude A (m/s)", "Success rate against the current amplitude", limits)
    return stats


def fault_penalty_rows(flight_stats: dict) -> list:
    """Markdown rows `| flight | penalty [interval] | …` of every flight's within-budget fault penalty."""
    cell = lambda d: f"{d['difference']:+.4f} [{d['interval_95'][0]:+.4f}, {d['interval_95'][1]:+.4f}]"
    return [f"| {label} | " + " | ".join(cell(st["within_budget"]["fault_penalty"][t]) for t in FAULT_TYPES[1:]) + " |"
            for label, st in flight_stats.items()]


def _pct(r):
    lo, hi = r["interval_95"]
    return f"{r['rate']:.4f} [{lo:.4f}, {hi:.4f}] (n = {r['n']})"


def _never_started(stats) -> list:
    """A line when some draws' faults begin only after the horizon: they count as no-fault draws."""
    never = max(st["faults_never_started"] for st in stats["flights"].values())
    if not never:
        return []
    return [f"{never} draw(s) have faults that begin only after the horizon: they count as no-fault draws in "
            "every statistic below (no verdict on a fault that never started).", ""]


def render_report(stats: dict, result: MonteCarloResult) -> str:
    """report.md: the within-budget headline, the fault penalty, the paired tests, the outcomes."""
    w = stats["within_budget_share"]
    lines = [f"# Monte Carlo: n = {result.n} draws per flight, seed {result.seed}", "",
             f"Within the thrust budget (margin ≥ 0): {_pct(w)}.", "",
             *_never_started(stats),
             "## Success on the within-budget draws, by fault type", "",
             "| flight | " + " | ".join(FAULT_TYPES) + " | lost after a fault's onset: caused by it | lost regardless |",
             "|---|" + "---|" * (len(FAULT_TYPES) + 2)]
    for label, st in stats["flights"].items():
        wb = st["within_budget"]
        lines.append(f"| {label} | " + " | ".join(_pct(wb["success_by_fault_type"][t]) for t in FAULT_TYPES)
                     + f" | {wb['lost_after_fault_onset']} | {wb['lost_after_onset_regardless']} |")
    lines += ["", "## Success, tracking, effort and settling", "",
              "Medians [p25, p75] over the draws each flight kept within the budget; settled: every axis within "
              "0.01 by the end, and the worst axis's settling time.", "",
              "| flight | success, all draws | within budget | ∫‖e‖² dt | ∫‖u_c‖² dt | settled | settling time (s) |",
              "|---|---|---|---|---|---|---|"]
    quartiles = lambda q: f"{q['p50']:.4g} [{q['p25']:.4g}, {q['p75']:.4g}]"
    for label, st in stats["flights"].items():
        lines.append(f"| {label} | {_pct(st['success'])} | {_pct(st['within_budget']['success'])} | "
                     f"{quartiles(st['int_e2_kept'])} | {quartiles(st['int_uc2_kept'])} | {st['settled_share']:.3f} | "
                     f"{quartiles(st['settling_time_max'])} |")
    lines += ["", "## Fault penalty (no-fault success − success with the fault; within budget, Newcombe 95 %)", "",
              "| flight | " + " | ".join(FAULT_TYPES[1:]) + " |", "|---|" + "---|" * (len(FAULT_TYPES) - 1)]
    lines += fault_penalty_rows(stats["flights"])
    lines += ["", "## Paired comparisons (same draws; exact McNemar)", "",
              "| pair | draws | both kept | only first | only second | neither | p |", "|---|---|---|---|---|---|---|"]
    for pair, d in stats["paired"].items():
        for which, p in d.items():
            lines.append(f"| {pair} | {which} | {p['both']} | {p['only_first']} | {p['only_second']} | "
                         f"{p['neither']} | {p['mcnemar_p']:.3g} |")
    lines += ["", "## Outcomes (all draws)", "", "| flight | " + " | ".join(TAXONOMY) + " |",
              "|---|" + "---|" * len(TAXONOMY)]
    for label, st in stats["flights"].items():
        lines.append(f"| {label} | " + " | ".join(str(st["outcomes"][c]) for c in TAXONOMY) + " |")
    lines += ["", "## Verdict check (boundary draws rerun at dt/5)", "",
              "| flight | boundary draws | rerun | agree | agreement | kept at dt, lost at dt/5 | lost at dt, kept at dt/5 |",
              "|---|---|---|---|---|---|---|"]
    for label, st in stats["flights"].items():
        v = st["verdict_check"]
        lines.append(f"| {label} | {v['boundary_draws']} | {v['rerun']} | {v['agree']} | {v['agreement']:.4f} | "
                     f"{v['kept_at_dt_lost_at_fine']} | {v['lost_at_dt_kept_at_fine']} |")
    lines += ["", "Outcome and field definitions: docs/montecarlo.md.", ""]
    return "\n".join(lines)
