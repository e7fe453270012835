"""Writers of the paper study: figures (``write_figures``), the report (``render_markdown``,
``result_record``) and the whole result folder (``write_paper``)."""

from __future__ import annotations

import jax
import numpy as np

from ..analysis.claims import THRESHOLDS
from ..control.envelope import band
from ..physics.current import FEASIBLE_AMPLITUDE, PAPER_AMPLITUDE, inertial_current
from ..physics.thrusters import U_MAX, paper_fault, fault_effectiveness
from ..sim.scenario import PPC_U_MAX
from ..studies import paper as study
from .drawing import Drawing
from .records import jsonable, result_folder, with_provenance, write_json, write_text_atomic


# the figures' time series, one compiled program each: run eagerly, every operation of the vmap would be
# dispatched (and, in a fresh process, compiled) as a program of its own
_fault_series = jax.jit(jax.vmap(lambda fault, t: fault_effectiveness(fault, t)[0], in_axes=(None, 0)))
_current_speed_series = jax.jit(jax.vmap(lambda current, t: inertial_current(current, t)[0][0], in_axes=(None, 0)))


def _case_arrays(result, case):
    trace = result.recorded.trace_of(case)
    lo, hi = (np.asarray(v) for v in band(result.recorded.scenario_of(case).envelope, trace.e[0]))
    return trace, lo, hi


def write_figures(result: study.PaperResult, folder, drawing: Drawing):
    """The paper's Figs 4–17 and the extra figures, as PNG files in ``folder``, drawn by ``drawing``
    (``output.drawing``). Returns once every file is written."""
    folder.mkdir(parents=True, exist_ok=True)
    A = FEASIBLE_AMPLITUDE
    t = None
    for (tr, f), (fig_e, fig_d) in study.FIGURE_NUMBERS.items():
        case = study.Case("grid", tr, f, "table3", "tsppc", A, U_MAX)
        r, lo, hi = _case_arrays(result, case)
        t = r.t
        title = f"{tr} line, {f} fault, table3 envelope, A = {A:g} m/s, {U_MAX:g} N"
        drawing.draw("tracking_errors", folder / f"fig{fig_e:02d}_tracking_{tr}_{f}.png", t, r.e, r.rho, lo, hi,
                     r.alive, f"Fig. {fig_e}: tracking errors — {title}")
        drawing.draw("observation_errors", folder / f"fig{fig_d:02d}_observer_{tr}_{f}.png", t, r.D, r.law.D_hat,
                     r.alive, f"Fig. {fig_d}: observation errors — {title}")
    for fig_no, axis, axis_name in ((16, 0, "surge"), (17, 5, "yaw")):
        series = {}
        for c, label in (("tsppc", "TSPPC"), ("tsppc_no_aux", "TSPPC without (23)"), ("ppc", "PPC")):
            r, lo, hi = _case_arrays(result, study.comparison(A, "straight", c))
            series[label] = (r.e[:, axis], hi[axis] * r.rho[:, axis], lo[axis] * r.rho[:, axis], r.alive)
        drawing.draw("comparison", folder / f"fig{fig_no}_tsppc_vs_ppc_{axis_name}.png", t, series, axis,
                     f"Fig. {fig_no}: {axis_name} error, abrupt fault, {PPC_U_MAX:g} N, A = {A:g} m/s")
    abrupt = study.Case("grid", "straight", "abrupt", "table3", "tsppc", A, U_MAX)
    r, _, _ = _case_arrays(result, abrupt)
    drawing.draw("thrusters", folder / "thrusters_straight_abrupt.png", t, r.u, r.u_c, U_MAX, r.alive,
                 f"Thruster commands, straight line, abrupt fault, A = {A:g} m/s")
    profiles = {f"{name} ({eq})": np.asarray(_fault_series(paper_fault(name), t))
                for name, eq in (("incipient", 35), ("intermittent", 36), ("abrupt", 37))}
    drawing.draw("fault_profiles", folder / "fault_profiles.png", t, profiles)
    for tr in study.TRAJECTORIES:
        r, _, _ = _case_arrays(result, study.Case("grid", tr, "abrupt", "table3", "tsppc", A, U_MAX))
        drawing.draw("path3d", folder / f"path3d_{tr}.png", r.eta, r.eta_d, r.alive,
                     f"{tr} trajectory, abrupt fault, A = {A:g} m/s")
    literal = study.Case("grid", "straight", "incipient", "table3", "tsppc", PAPER_AMPLITUDE, U_MAX)
    r, lo, hi = _case_arrays(result, literal)
    current = result.recorded.scenario_of(literal).current
    v_c = np.asarray(_current_speed_series(current, t))
    lim = {(l["u_max"], l["k_thruster1"]): l for l in result.thrust_budget["limits"]}
    drawing.draw("literal_current", folder / "literal_current_straight.png", t, r.e, r.rho, lo, hi, r.alive, v_c,
                 lim[(U_MAX, 0.0)]["sustainable_speed"],
                 f"The paper's literal current A = {PAPER_AMPLITUDE:g} m/s, straight line, {U_MAX:g} N")
    series = {}
    for env in study.ENVELOPES:
        r, lo, hi = _case_arrays(result, study.Case("grid", "straight", "abrupt", env, "tsppc", A, U_MAX))
        series[f"TSPPC, {env}"] = (r.e[:, 0], hi[0] * r.rho[:, 0], lo[0] * r.rho[:, 0], r.alive)
    drawing.draw("comparison", folder / "envelope_presets_surge.png", t, series, 0,
                 "Surge error under the two envelope presets (t_f = 80 s and 20 s)")
    amps = np.asarray(study.SWEEP_AMPLITUDES)
    curves = {}
    for u in (U_MAX, PPC_U_MAX):
        s = result.summary_of(*(study.current_case(u, a) for a in study.SWEEP_AMPLITUDES))
        curves[f"TSPPC, {u:g} N"] = (np.asarray(s.metrics.max_ratio), ~s.success)
    drawing.draw("current_sweep", folder / "current_sweep.png", amps, curves,
                 {f"budget limit {u:g} N": v["budget_amplitude_no_fault"] for u, v in result.current_thresholds.items()},
                 "Straight line, abrupt fault: envelope ratio against the current amplitude")
    drawing.draw("umax_sweep", folder / "umax_sweep.png", np.asarray(study.SWEEP_U_MAX), _umax_curves(result),
                 f"Straight line, abrupt fault, A = {A:g} m/s: what each part of TSPPC contributes")
    drawing.wait()


def _umax_curves(result):
    curves = {}
    for c in study.SWEEP_CONTROLLERS:
        s = result.summary_of(*(study.umax_case(c, u) for u in study.SWEEP_U_MAX))
        curves[c] = {"int_e2": np.asarray(s.metrics.int_e2), "violated": np.asarray(s.status.violated),
                     "saturation": s.saturation_fraction, "max_ratio": np.asarray(s.metrics.max_ratio)}
    return curves


def _claim_record(c):
    return {"key": c.key, "claim": c.text, "setting": c.setting, "holds": c.holds,
            "deciding_value": c.deciding_value, "cases_holding": c.cases_holding, "cases": len(c.cases),
            "case_names": list(c.cases)}


def result_record(result: study.PaperResult) -> dict:
    """summary.json: claims (per gain set), thresholds, budget, literal current, sweeps, every case."""
    cases = []
    for run in (result.recorded, result.swept):
        for case, row in zip(run.cases, run.summary.rows()):
            cases.append({"name": case.name, "case": jsonable(case), "metrics": row})
    amps = np.asarray(study.SWEEP_AMPLITUDES)
    return {
        "claims": [_claim_record(c) for c in result.claims],
        "claims_other_gains": {label: [_claim_record(c) for c in claims]
                               for label, claims in result.other_claims.items()},
        "thresholds": THRESHOLDS,
        "thrust_budget": result.thrust_budget,
        "literal_current": list(result.literal_current),
        "current_sweep": {"amplitudes": amps, "thresholds": {f"{u:g}": v for u, v in result.current_thresholds.items()},
                          "curves": {f"TSPPC, {u:g} N": {
                              "max_ratio": result.summary_of(*(study.current_case(u, a) for a in amps)).metrics.max_ratio,
                              "violated": ~result.summary_of(*(study.current_case(u, a) for a in amps)).success}
                              for u in result.current_thresholds}},
        "umax_sweep": {"u_max": study.SWEEP_U_MAX, "saturating_u_max": result.saturating_u_max,
                       "curves": _umax_curves(result)},
        "cases": cases,
        "wall_time_s": result.wall_time_s,
    }


def _fmt(v, digits=4):
    if v is None:
        return "—"
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, float):
        return "—" if not np.isfinite(v) else f"{v:.{digits}g}"
    return str(v)


def _cell(text):
    return text.replace("|", "\\|")


def render_markdown(result: study.PaperResult) -> str:
    """summary.md: the claims table, the thrust budget and the literal current, every case."""
    lines = _claims_section(result) + _budget_section(result) + _cases_section(result)
    return "\n".join(lines) + "\n"


def _claims_section(result) -> list:
    labels = list(result.other_claims)
    other = {label: {(c.key, c.setting): c for c in claims} for label, claims in result.other_claims.items()}
    head = "| claim | setting | verdict | deciding number |" + "".join(f" {l}: verdict | {l}: number |" for l in labels)
    lines = ["# Reproduction of the paper's Section V", "",
             f"Generated by `uasnn reproduce` ({result.duration:g} s per rollout, dt = {result.dt:g} s, wall time "
             f"{result.wall_time_s:.0f} s). Numbers from `summary.json`; figures in `figures/`.", "",
             "## Claims", "", head, "|---|---|---|---|" + "---|---|" * len(labels)]
    verdict = lambda c: (f"**{'holds' if c.holds else 'fails'}**"
                         + (f" ({c.cases_holding}/{len(c.cases)} cases)" if c.cases_holding is not None else ""))
    for c in result.claims:
        row = f"| {_cell(c.text)} | {c.setting} | {verdict(c)} | {_fmt(c.deciding_value)} |"
        for label in labels:
            o = other[label].get((c.key, c.setting))
            row += f" {verdict(o)} | {_fmt(o.deciding_value)} |" if o else " — | — |"
        lines.append(row)
    if labels:
        lines += ["", f"Columns {', '.join(labels)}: the same cases under those gains (`--gains`); the saturated "
                  "u_max comparison is run with the main gains only."]
    lines += ["", "The auxiliary system (23) cannot grow under (26): d(½‖z_a‖²)/dt ≤ −(λ_min(K₃) − ½)‖z_a‖²,",
              "so ‖z_a‖ decays from 2σ to σ and freezes (docs/model.md §5) and K₄z_a stays below 2σλ_max(K₄) = 2·10⁻⁴.",
              "Any TSPPC-vs-PPC difference comes from the envelope; the rows for the auxiliary system and",
              "`figures/umax_sweep.png` (TSPPC with (23), without it, the variant, PPC) show it.", "",
              "A rollout that leaves its envelope fails every per-case claim: what it would have done",
              "after that is not simulated (the loop cannot be continued finitely, docs/model.md §4).", ""]
    return lines


def _budget_section(result) -> list:
    lines = []
    b = result.thrust_budget
    lines += ["## Thrust budget", "",
              f"Holding station in the literal current's peak (2A = {b['peak_current_speed']:g} m/s) needs "
              f"{b['force_needed_at_peak']:.0f} N of surge (truth drag, +20 %).", "",
              "| u_max (N) | k of thruster 1 | max surge force (N) | sustainable speed (m/s) | sustainable A (m/s) |",
              "|---|---|---|---|---|"]
    for l in b["limits"]:
        lines.append(f"| {l['u_max']:g} | {l['k_thruster1']:g} | {l['max_surge_force']:.1f} | "
                     f"{l['sustainable_speed']:.3f} | {l['sustainable_amplitude']:.3f} |")
    lines += ["", "Current sweep (TSPPC, straight line, abrupt fault): "]
    for u, v in result.current_thresholds.items():
        lines.append(f"- {u:g} N: envelope kept up to A = {_fmt(v['largest_amplitude_kept'])} m/s, lost from "
                     f"A = {_fmt(v['smallest_amplitude_lost'])} m/s; budget limit A = "
                     f"{v['budget_amplitude_no_fault']:.3f} m/s (k₁ = 0.6: {v['budget_amplitude_k1_0.6']:.3f}).")
    lines += ["", f"## The literal current (A = {PAPER_AMPLITUDE:g} m/s)", "",
              f"The current's speed passes the sustainable {b['limits'][0]['sustainable_speed']:.2f} m/s "
              f"({U_MAX:g} N, no fault) at t = {b['literal_exceeds_budget_at']:.1f} s. From then on the thrusters "
              "cannot hold the vehicle: the current pushes it along +x, the surge error (which starts at "
              "−1.5 m, so its band is (−ρ, 0) with δ = 0) is driven up through 0 and leaves its envelope "
              "a few seconds later, before any fault has begun. Every controller fails there; see "
              "`figures/literal_current_straight.png` and `figures/current_sweep.png`.", "",
              "| case | rollout ended at (s) | axis | current speed then (m/s) | share of steps saturated before |",
              "|---|---|---|---|---|"]
    for l in result.literal_current:
        lines.append(f"| {l['case']} | {_fmt(l['t_end'])} | {', '.join(l['axes_out']) or '—'} | "
                     f"{_fmt(l['current_speed_at_end'])} | {_fmt(l['saturation_fraction_before'])} |")
    return lines


def _cases_section(result) -> list:
    lines = []
    lines += ["", "## Cases", "",
              "| case | max \\|e\\|/ρ | ended | max settling (s) | max final \\|e\\| | saturated | observer RMS / D RMS "
              "| κ₁ min | κ₂ min | stiffness |", "|---|---|---|---|---|---|---|---|---|---|"]
    for run in (result.recorded, result.swept):
        s = run.summary
        for i, case in enumerate(run.cases):
            m = s.row(i)
            ended = "violated" if m["violated"] else "singular" if m["singular"] else "diverged" if m["diverged"] else "—"
            if np.isfinite(m["t_end"]):
                ended += f" at {m['t_end']:.2f} s"
            lines.append(f"| {case.name} | {_fmt(m['max_ratio'])} | {ended} | {_fmt(m['settling_time_max'])} | "
                         f"{_fmt(max(m['final_abs_error']))} | {_fmt(m['saturation_fraction'])} | "
                         f"{_fmt(m['observer_relative'])} | {_fmt(m['kappa1_min'])} | {_fmt(m['kappa2_min'])} | "
                         f"{_fmt(m['stiffness'])} |")
    return lines


def write_paper(result: study.PaperResult, out, config: dict, force=False, drawing: Drawing | None = None):
    """The whole result folder, atomically: figures/ (drawn by ``drawing``, as ``write_figures``),
    summary.md, summary.json, config.json; None draws every figure in this process."""
    with result_folder(out, force) as tmp:
        write_figures(result, tmp / "figures", drawing or Drawing(workers=0))
        write_json(tmp / "summary.json", result_record(result))
        write_text_atomic(tmp / "summary.md", with_provenance(render_markdown(result), config))
        write_json(tmp / "config.json", config)
