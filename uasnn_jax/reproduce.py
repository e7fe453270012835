"""``uasnn reproduce``: every experiment of the paper's Section V, its figures and claims."""

from __future__ import annotations

import math
import time
from pathlib import Path

import jax
import numpy as np

from . import plots
from .budget import thrust_budget
from .claims import THRESHOLDS, aux_claim, comparison_claim, group_claims
from .current import FEASIBLE_AMPLITUDE, PAPER_AMPLITUDE, PAPER_OMEGA, inertial_current
from .envelope import band
from .experiments import case, run_cases
from .gains import paper_gains
from .io import pytree_to_dict, run_metadata, signature_defaults, write_json
from .scenario import PPC_U_MAX, paper_scenario
from .thrusters import fault_effectiveness, incipient_fault, intermittent_fault, abrupt_fault

TRAJECTORIES = ("straight", "spiral")
FAULTS = ("incipient", "intermittent", "abrupt")
ENVELOPES = ("table3", "tf20")
CURRENTS = (FEASIBLE_AMPLITUDE, PAPER_AMPLITUDE)
COMPARISON_CONTROLLERS = ("tsppc", "tsppc_no_aux", "ppc")
SWEEP_U_MAX = (10.0, 12.5, 15.0, 20.0, 25.0, 30.0, 40.0, 60.0, 85.0)
SATURATED_SHARE = 0.05  # "saturated for a real share of the run"
SWEEP_CONTROLLERS = ("tsppc", "tsppc_no_aux", "tsppc_variant", "ppc")
SWEEP_AMPLITUDES = tuple(np.round(np.linspace(0.0, 2.0, 21), 3))
FIGURE_NUMBERS = {("straight", "incipient"): (4, 5), ("straight", "intermittent"): (6, 7),
                  ("straight", "abrupt"): (8, 9), ("spiral", "incipient"): (10, 11),
                  ("spiral", "intermittent"): (12, 13), ("spiral", "abrupt"): (14, 15)}


def grid_cases():
    return [case(f"{tr}_{f}_{env}_A{a:g}", trajectory=tr, fault=f, envelope=env, current_amplitude=a,
                 u_max=60.0)
            for a in CURRENTS for env in ENVELOPES for tr in TRAJECTORIES for f in FAULTS]


def comparison_cases():
    return [case(f"cmp_{c}_{tr}_A{a:g}", c, trajectory=tr, fault="abrupt", current_amplitude=a,
                 u_max=PPC_U_MAX)
            for a in CURRENTS for tr in TRAJECTORIES for c in COMPARISON_CONTROLLERS]


def umax_cases():
    return [case(f"umax_{c}_{u:g}", c, trajectory="straight", fault="abrupt",
                 current_amplitude=FEASIBLE_AMPLITUDE, u_max=u)
            for c in SWEEP_CONTROLLERS for u in SWEEP_U_MAX]


def current_cases():
    return [case(f"current_{u:g}_A{a:g}", "tsppc", trajectory="straight", fault="abrupt",
                 current_amplitude=float(a), u_max=u)
            for u in (60.0, PPC_U_MAX) for a in SWEEP_AMPLITUDES]


def _pick(tree, i):
    return jax.tree_util.tree_map(lambda x: np.asarray(x[i]), tree)


class _Progress:
    def __init__(self, total):
        self.total, self.done, self.start = total, 0, time.perf_counter()

    def step(self, label):
        self.done += 1
        elapsed = time.perf_counter() - self.start
        eta = elapsed / self.done * (self.total - self.done)
        print(f"[{self.done}/{self.total}] {label}  ({elapsed:.1f} s elapsed, ETA {eta:.0f} s)", flush=True)


def reproduce(out="results/paper", duration=100.0, dt=0.01, save_every=10):
    """Run everything, write figures, summary.md/json and config.json under ``out``."""
    out = Path(out)
    figs = out / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    gains = paper_gains()
    common = dict(duration=duration, dt=dt)
    progress = _Progress(4)
    t_start = time.perf_counter()

    recorded = grid_cases() + comparison_cases()
    rec_batch, rec, rec_summ = run_cases(recorded, gains, common=common, save_every=save_every)
    progress.step(f"{len(recorded)} recorded rollouts (paper grid and TSPPC-vs-PPC), one vmap")
    swept = umax_cases() + current_cases()
    _, _, sweep_summ = run_cases(swept, gains, common=common, metrics_only=True)
    progress.step(f"{len(swept)} metrics-only rollouts (u_max and current sweeps), one vmap")

    by_name = {c["name"]: (i, s) for i, (c, s) in enumerate(zip(recorded, rec_summ))}
    sweep_by_name = {c["name"]: s for c, s in zip(swept, sweep_summ)}

    # --- claims ---------------------------------------------------------------------------
    claims = []
    for a in CURRENTS:
        for env in ENVELOPES:
            names = [f"{tr}_{f}_{env}_A{a:g}" for tr in TRAJECTORIES for f in FAULTS]
            label = f"TSPPC, 6 cases (2 trajectories × 3 faults), envelope {env}, A = {a:g} m/s, 60 N"
            claims += [{**row, "case_names": names}
                       for row in group_claims([by_name[n][1] for n in names], label)]
    for a in CURRENTS:
        for tr in TRAJECTORIES:
            name = lambda c: f"cmp_{c}_{tr}_A{a:g}"
            get = lambda c: by_name[name(c)][1]
            label = f"{tr}, abrupt fault, {PPC_U_MAX:g} N, A = {a:g} m/s"
            claims.append({**comparison_claim(get("tsppc"), get("ppc"), label),
                           "case_names": [name("tsppc"), name("ppc")]})
            claims.append({**aux_claim(get("tsppc"), get("tsppc_no_aux"), label),
                           "case_names": [name("tsppc"), name("tsppc_no_aux")]})
    sat = [(u, sweep_by_name[f"umax_tsppc_{u:g}"]) for u in SWEEP_U_MAX]
    saturating = [u for u, s in sat if (s["saturation_fraction"] or 0) >= SATURATED_SHARE and not s["violated"]]
    u_low = max(saturating) if saturating else min(SWEEP_U_MAX)
    name = lambda c: f"umax_{c}_{u_low:g}"
    get = lambda c: sweep_by_name[name(c)]
    label = (f"straight, abrupt fault, {u_low:g} N (TSPPC saturated "
             f"{100 * get('tsppc')['saturation_fraction']:.0f} % of steps), A = {FEASIBLE_AMPLITUDE:g} m/s")
    claims.append({**comparison_claim(get("tsppc"), get("ppc"), label), "case_names": [name("tsppc"), name("ppc")]})
    claims.append({**aux_claim(get("tsppc"), get("tsppc_no_aux"), label),
                   "case_names": [name("tsppc"), name("tsppc_no_aux")]})

    # --- thrust budget and the literal current -----------------------------------------------
    literal_sc = paper_scenario("straight", "incipient", current_amplitude=PAPER_AMPLITUDE, **common)
    budget = thrust_budget(literal_sc)
    lim = {(l["u_max"], l["k_thruster1"]): l for l in budget["limits"]}
    v_sust = lim[(60.0, 0.0)]["sustainable_speed"]
    # V_c = A (1 − cos ωt) first exceeds the sustainable speed at this time
    budget["literal_exceeds_budget_at"] = math.acos(1.0 - v_sust / PAPER_AMPLITUDE) / PAPER_OMEGA
    literal = []
    for tr in TRAJECTORIES:
        for f in FAULTS:
            s = by_name[f"{tr}_{f}_table3_A{PAPER_AMPLITUDE:g}"][1]
            tv = s["t_violation"]
            speed = None if tv is None else float(inertial_current(literal_sc.current, tv)[0][0])
            literal.append({"case": f"{tr}/{f}", "t_violation": tv, "axes_out": s["axes_out"],
                            "current_speed_at_violation": speed,
                            "saturation_fraction_before": s["saturation_fraction"]})
    amps = np.asarray(SWEEP_AMPLITUDES)
    sweep_curves, thresholds = {}, {}
    for u in (60.0, PPC_U_MAX):
        ss = [sweep_by_name[f"current_{u:g}_A{a:g}"] for a in amps]
        viol = np.array([s["violated"] for s in ss])
        sweep_curves[f"TSPPC, {u:g} N"] = (np.array([s["max_envelope_ratio"] for s in ss]), viol)
        kept = amps[~viol]
        thresholds[u] = {"largest_amplitude_kept": float(kept.max()) if kept.size else None,
                         "smallest_amplitude_lost": float(amps[viol].min()) if viol.any() else None,
                         "budget_amplitude_no_fault": lim[(u, 0.0)]["sustainable_amplitude"],
                         "budget_amplitude_k1_0.6": lim[(u, 0.6)]["sustainable_amplitude"]}
    progress.step("claims, thrust budget, sweeps")

    # --- figures --------------------------------------------------------------------------
    t = np.asarray(rec.t[0])

    def case_arrays(name):
        i = by_name[name][0]
        r = _pick(rec, i)
        sc = _pick(rec_batch, i)
        lo, hi = (np.asarray(v) for v in band(sc.envelope, r.e[0]))
        return r, sc, lo, hi

    for (tr, f), (fig_e, fig_d) in FIGURE_NUMBERS.items():
        r, _, lo, hi = case_arrays(f"{tr}_{f}_table3_A{FEASIBLE_AMPLITUDE:g}")
        title = f"{tr} line, {f} fault, table3 envelope, A = {FEASIBLE_AMPLITUDE:g} m/s, 60 N"
        plots.tracking_errors(figs / f"fig{fig_e:02d}_tracking_{tr}_{f}.png", t, r.e, r.rho, lo, hi, r.alive,
                              f"Fig. {fig_e}: tracking errors — {title}")
        plots.observation_errors(figs / f"fig{fig_d:02d}_observer_{tr}_{f}.png", t, r.D, r.D_hat, r.alive,
                                 f"Fig. {fig_d}: observation errors — {title}")
    for fig_no, axis, axis_name in ((16, 0, "surge"), (17, 5, "yaw")):
        series = {}
        for c, label in (("tsppc", "TSPPC"), ("tsppc_no_aux", "TSPPC without (23)"), ("ppc", "PPC")):
            r, _, lo, hi = case_arrays(f"cmp_{c}_straight_A{FEASIBLE_AMPLITUDE:g}")
            series[label] = (r.e[:, axis], hi[axis] * r.rho[:, axis], lo[axis] * r.rho[:, axis], r.alive)
        plots.comparison(figs / f"fig{fig_no}_tsppc_vs_ppc_{axis_name}.png", t, series, axis,
                         f"Fig. {fig_no}: {axis_name} error, abrupt fault, {PPC_U_MAX:g} N, "
                         f"A = {FEASIBLE_AMPLITUDE:g} m/s")
    r, sc, lo, hi = case_arrays(f"straight_abrupt_table3_A{FEASIBLE_AMPLITUDE:g}")
    plots.thrusters(figs / "thrusters_straight_abrupt.png", t, r.u, r.u_c, 60.0, r.alive,
                    "Thruster commands, straight line, abrupt fault, A = 0.25 m/s")
    profiles = {name: np.asarray(jax.vmap(lambda tt: fault_effectiveness(fn(), tt)[0])(t))
                for name, fn in (("incipient (35)", incipient_fault), ("intermittent (36)", intermittent_fault),
                                 ("abrupt (37)", abrupt_fault))}
    plots.fault_profiles(figs / "fault_profiles.png", t, profiles)
    for tr in TRAJECTORIES:
        r, *_ = case_arrays(f"{tr}_abrupt_table3_A{FEASIBLE_AMPLITUDE:g}")
        plots.path3d(figs / f"path3d_{tr}.png", r.eta, r.eta_d, r.alive,
                     f"{tr} trajectory, abrupt fault, A = {FEASIBLE_AMPLITUDE:g} m/s")
    r, sc, lo, hi = case_arrays(f"straight_incipient_table3_A{PAPER_AMPLITUDE:g}")
    v_c = np.asarray(jax.vmap(lambda tt: inertial_current(sc.current, tt)[0][0])(t))
    plots.literal_current(figs / "literal_current_straight.png", t, r.e, r.rho, lo, hi, r.alive, v_c,
                          lim[(60.0, 0.0)]["sustainable_speed"],
                          "The paper's literal current A = 2 m/s, straight line, 60 N")
    series = {}
    for env in ENVELOPES:
        r, _, lo, hi = case_arrays(f"straight_abrupt_{env}_A{FEASIBLE_AMPLITUDE:g}")
        series[f"TSPPC, {env}"] = (r.e[:, 0], hi[0] * r.rho[:, 0], lo[0] * r.rho[:, 0], r.alive)
    plots.comparison(figs / "envelope_presets_surge.png", t, series, 0,
                     "Surge error under the two envelope presets (t_f = 80 s and 20 s)")
    plots.current_sweep(figs / "current_sweep.png", amps, sweep_curves,
                        {f"budget limit {u:g} N": thresholds[u]["budget_amplitude_no_fault"] for u in thresholds},
                        "Straight line, abrupt fault: envelope ratio against the current amplitude")
    umax_curves = {}
    for c in SWEEP_CONTROLLERS:
        ss = [sweep_by_name[f"umax_{c}_{u:g}"] for u in SWEEP_U_MAX]
        umax_curves[c] = {"int_e2": np.array([s["int_e2"] for s in ss]),
                          "violated": np.array([s["violated"] for s in ss]),
                          "saturation": np.array([s["saturation_fraction"] for s in ss]),
                          "max_ratio": np.array([s["max_envelope_ratio"] for s in ss])}
    plots.umax_sweep(figs / "umax_sweep.png", np.asarray(SWEEP_U_MAX), umax_curves,
                     f"Straight line, abrupt fault, A = {FEASIBLE_AMPLITUDE:g} m/s: what each part of TSPPC contributes")
    progress.step("figures")

    wall = time.perf_counter() - t_start
    result = {
        "claims": claims,
        "thresholds": THRESHOLDS,
        "thrust_budget": budget,
        "literal_current": literal,
        "current_sweep": {"amplitudes": amps, "thresholds": {f"{u:g}": v for u, v in thresholds.items()},
                          "curves": {k: {"max_ratio": v[0], "violated": v[1]} for k, v in sweep_curves.items()}},
        "umax_sweep": {"u_max": SWEEP_U_MAX, "saturating_u_max": u_low,
                       "curves": {c: {k: v for k, v in d.items()} for c, d in umax_curves.items()}},
        "cases": [{"name": c["name"], "controller": c["controller"], "kwargs": c["kwargs"], "metrics": s}
                  for c, s in zip(recorded + swept, rec_summ + sweep_summ)],
        "wall_time_s": wall,
    }
    write_json(out / "summary.json", result)
    (out / "summary.md").write_text(render_markdown(result, duration))
    write_json(out / "config.json", run_metadata(
        "uasnn reproduce", out=str(out), duration=duration, dt=dt, save_every=save_every,
        paper_scenario_defaults=signature_defaults(paper_scenario), gains=pytree_to_dict(gains),
        example_scenario=pytree_to_dict(paper_scenario("straight", "incipient", **common)),
        cases=[{"name": c["name"], "kwargs": c["kwargs"]} for c in recorded + swept]))
    print(f"wrote {out}/summary.md, summary.json, config.json and {len(list(figs.glob('*.png')))} figures "
          f"in {wall:.1f} s")
    return result


def _fmt(v, digits=4):
    if v is None:
        return "—"
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return str(v)


def _cell(text):
    return text.replace("|", "\\|")


def render_markdown(result, duration):
    lines = ["# Reproduction of the paper's Section V", "",
             f"Generated by `uasnn reproduce` ({duration:g} s per rollout, wall time "
             f"{result['wall_time_s']:.0f} s). Numbers from `summary.json`; figures in `figures/`.", "",
             "## Claims", "", "| claim | setting | verdict | deciding number |", "|---|---|---|---|"]
    for c in result["claims"]:
        extra = f" ({c['cases_holding']}/{c['cases']} cases)" if "cases" in c else ""
        lines.append(f"| {_cell(c['claim'])} | {c['setting']} | **{'holds' if c['holds'] else 'fails'}**{extra} | "
                     f"{_fmt(c['deciding_value'])} |")
    lines += ["", "The auxiliary system (23) cannot grow under (26): d(½‖z_a‖²)/dt ≤ −(λ_min(K₃) − ½)‖z_a‖²,",
              "so ‖z_a‖ decays from 2σ to σ and freezes (SPEC §5) and K₄z_a stays below 2σλ_max(K₄) = 2·10⁻⁴.",
              "Any TSPPC-vs-PPC difference comes from the envelope; the rows for the auxiliary system and",
              "`figures/umax_sweep.png` (TSPPC with (23), without it, the variant, PPC) show it.", "",
              "A rollout that leaves its envelope fails every per-case claim: what it would have done",
              "after that is not simulated (the loop cannot be continued finitely, SPEC §4).", ""]
    b = result["thrust_budget"]
    lines += ["## Thrust budget", "",
              f"Holding station in the literal current's peak (2A = {b['peak_current_speed']:g} m/s) needs "
              f"{b['force_needed_at_peak']:.0f} N of surge (truth drag, +20 %).", "",
              "| u_max (N) | k of thruster 1 | max surge force (N) | sustainable speed (m/s) | sustainable A (m/s) |",
              "|---|---|---|---|---|"]
    for l in b["limits"]:
        lines.append(f"| {l['u_max']:g} | {l['k_thruster1']:g} | {l['max_surge_force']:.1f} | "
                     f"{l['sustainable_speed']:.3f} | {l['sustainable_amplitude']:.3f} |")
    lines += ["", "Current sweep (TSPPC, straight line, abrupt fault): "]
    for u, v in result["current_sweep"]["thresholds"].items():
        lines.append(f"- {u} N: envelope kept up to A = {_fmt(v['largest_amplitude_kept'])} m/s, lost from "
                     f"A = {_fmt(v['smallest_amplitude_lost'])} m/s; budget limit A = "
                     f"{v['budget_amplitude_no_fault']:.3f} m/s (k₁ = 0.6: {v['budget_amplitude_k1_0.6']:.3f}).")
    lines += ["", "## The literal current (A = 2 m/s)", "",
              f"The current's speed passes the sustainable {b['limits'][0]['sustainable_speed']:.2f} m/s "
              f"(60 N, no fault) at t = {b['literal_exceeds_budget_at']:.1f} s. From then on the thrusters "
              "cannot hold the vehicle: the current pushes it along +x, the surge error (which starts at "
              "−1.5 m, so its band is (−ρ, 0) with δ = 0) is driven up through 0 and leaves its envelope "
              "a few seconds later, before any fault has begun. Every controller fails there; see "
              "`figures/literal_current_straight.png` and `figures/current_sweep.png`.", "",
              "| case | envelope lost at (s) | axis | current speed then (m/s) | share of steps saturated before |",
              "|---|---|---|---|---|"]
    for l in result["literal_current"]:
        lines.append(f"| {l['case']} | {_fmt(l['t_violation'])} | {', '.join(l['axes_out']) or '—'} | "
                     f"{_fmt(l['current_speed_at_violation'])} | {_fmt(l['saturation_fraction_before'])} |")
    lines += ["", "## Cases", "",
              "| case | max \\|e\\|/ρ | ended | max settling (s) | max final \\|e\\| | saturated | observer RMS | κ₁ min | κ₂ min | stiffness |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for c in result["cases"]:
        m = c["metrics"]
        ended = "violated" if m["violated"] else "singular" if m["singular"] else "diverged" if m["diverged"] else "—"
        if m["t_end"] is not None:
            ended += f" at {m['t_end']:.2f} s"
        settle = None if any(v is None for v in m["settling_time"]) else max(m["settling_time"])
        lines.append(f"| {c['name']} | {_fmt(m['max_envelope_ratio'])} | {ended} | {_fmt(settle)} | "
                     f"{_fmt(max(m['final_abs_error']))} | {_fmt(m['saturation_fraction'])} | "
                     f"{_fmt(m['observer_rms'])} | {_fmt(m['kappa1_min'])} | {_fmt(m['kappa2_min'])} | "
                     f"{_fmt(m['stiffness'])} |")
    return "\n".join(lines) + "\n"
