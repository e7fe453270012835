"""``uasnn tune``: train, then compare paper vs tuned gains on the held-out set."""

from __future__ import annotations

import dataclasses
import functools
import shutil
import time

import jax
import jax.numpy as jnp
import numpy as np

from uasnn_jax import Summary, paper_gains, paper_scenario, simulate
from uasnn_jax.control import band
from uasnn_jax.sim import initial_envelope_ratio
from uasnn_jax.analysis import percentiles
from uasnn_jax.output import (fault_penalty_rows, flight_arrays, prepare_output, pytree_to_dict, result_folder, run_metadata, save_gains, with_provenance, write_json,
                              write_npz_atomic, write_text_atomic)
from uasnn_jax.physics import FAULT_TYPES
from uasnn_jax.sim import SETTLE_BY, scenario_of_draw
from uasnn_jax.studies import Flight, first_onset, outcome, run_montecarlo, study_statistics

from .best_of_many import best_of_many, random_gain_sets
from .es import ESConfig, es_train
from .objective import OBJECTIVES, aggregate, nominal_stiffness, reference_values, scenario_losses
from .params import Margins, from_gains, to_gains
from .train import TuneConfig, train, training_reference, write_history

ACCEPTANCE = {"after_fault_cut": 0.5, "tracking_cut": 0.30, "effort_rise": 0.20}
HELDOUT_SEED_OFFSET = 1_000_003  # held-out draws: PRNGKey(seed + offset), a key disjoint from training's
BEST_OF = 32  # gain sets tried per draw in the best-of-many check


def heldout_seed(cfg: TuneConfig) -> int:
    return cfg.seed + HELDOUT_SEED_OFFSET


def _stats(gains, summary: Summary, scenarios, reference, weights):
    """The objective and the continuous metrics of one flight on the held-out draws."""
    start = jax.vmap(initial_envelope_ratio)(scenarios)
    metrics = jax.tree_util.tree_map(jnp.asarray, summary.metrics)
    terms, total = scenario_losses(metrics, reference, start, weights, nominal_stiffness(gains, scenarios))
    weight = {k: getattr(weights, k) for k in terms}
    pct = lambda x: percentiles(x, (50, 90, 99))
    m = summary.metrics
    return {
        "objective": float(aggregate(jnp.asarray(total), weights)),
        "objective_mean": float(jnp.mean(total)),
        "weighted_terms_mean": {k: float(weight[k] * jnp.mean(v)) for k, v in terms.items()},
        "mean_int_epsilon2": float(np.mean(m.int_epsilon2)),
        "mean_int_uc2": float(np.mean(m.int_uc2)),
        "envelope_kept_rate": float(summary.success.mean()),
        "max_ratio": pct(m.max_ratio),
        "settling_time_max": pct(summary.settling_time_max),
        "settled_within_20s": float(np.mean(summary.settling_time_max <= SETTLE_BY)),
        "saturation_fraction": pct(summary.saturation_fraction),
        "kappa1_min": float(np.min(m.law.kappa1_min)),
        "kappa2_min": float(np.min(m.law.kappa2_min)),
        "kappa3": float(np.min(m.law.kappa3)),
        "stiffness_max": float(np.max(m.stiffness)),
        "stiffness_nominal": float(nominal_stiffness(gains, scenarios)),
        "diverged": int(np.sum(summary.status.diverged)),
        "singular": int(np.sum(summary.status.singular)),
    }


def tune_study(cfg: TuneConfig, out="results/tuning", resume=False, weights=None, margins=Margins(),
               force=False, es=ESConfig(), baseline=True, resolve=256):
    """Train, run the gradient-free baseline with the same wall time, then fly paper, tuned and
    baseline gains on the held-out draws (the Monte Carlo study: outcomes, fault penalty, paired
    McNemar) and write the result folder. ``weights``: default ``OBJECTIVES[cfg.objective]``."""
    weights = OBJECTIVES[cfg.objective] if weights is None else weights
    out = prepare_output(out, force=force or resume)
    t0 = time.perf_counter()
    started = run_metadata("uasnn tune")  # the revision and time the run started from
    raw, history = train(cfg, out, weights=weights, margins=margins, resume=resume)
    train_s = time.perf_counter() - t0
    tuned = to_gains(raw, margins)
    paper = paper_gains()
    envelope = ((np.exp(np.asarray(raw.log_k)), np.exp(np.asarray(raw.log_tf))) if raw.log_k is not None else None)
    flights = [Flight("paper", "tsppc", paper), Flight("tuned", "tsppc", tuned, envelope)]
    envelope_record = None if envelope is None else {"k": envelope[0], "tf": envelope[1]}
    es_history, es_raw = [], None
    budget_s = history[-1]["seconds"] - history[0]["seconds"]  # after the first (compiling) iteration
    if baseline:
        print(f"gradient-free baseline (ES) with the gradient run's training time after compilation, {budget_s:.0f} s",
              flush=True)
        es_raw, es_history = es_train(cfg, training_reference(cfg), budget_s, es, weights, margins)
        flights.append(Flight("es_baseline", "tsppc", to_gains(es_raw, margins)))
    print(f"held-out: {len(flights)} flights on {cfg.heldout} draws (seed {heldout_seed(cfg)})", flush=True)

    def progress(label, done, total, seconds):
        print(f"  {label}: {done}/{total} ({seconds:.0f} s)", flush=True)

    mc = run_montecarlo(cfg.heldout, heldout_seed(cfg), cfg.spec(), flights, within_budget=cfg.within_budget,
                        resolve=resolve, progress=progress)
    mc_stats = study_statistics(mc)
    build = functools.partial(scenario_of_draw, spec=cfg.spec(), controller="tsppc")
    held = jax.vmap(build)({k: jnp.asarray(v) for k, v in mc.params.items()})
    reference = {k: float(np.mean(v)) for k, v in reference_values(mc.summaries["paper"].metrics).items()}
    stats = {f.label: _stats(f.gains, mc.summaries[f.label], f.scenarios(held), reference, weights) for f in flights}
    after = {f.label: mc_stats["flights"][f.label]["within_budget"]["lost_after_fault_onset"] for f in flights}
    checks, verdicts = _acceptance(stats, after)
    sets, best = _best_of_many_evidence(mc, paper, raw, margins, cfg)
    result = {"config": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
              "weights": {k: getattr(weights, k) for k in weights.__dataclass_fields__},
              "es": dataclasses.asdict(es) if baseline else None,
              "heldout": {"seed": heldout_seed(cfg), "n": cfg.heldout, "within_budget_only": cfg.within_budget,
                          "flights": stats, "montecarlo": mc_stats},
              "acceptance": {k: {"value": checks[k], "holds": verdicts[k]} for k in checks},
              "best_of_many": {"gain_sets": len(sets), "draws": best,
                               "saved_by_some_set": int(sum(v > 0 for v in best.values()))},
              "train_seconds": history[-1]["seconds"],
              "train_wall_seconds": train_s,  # with compilation and the reference rollouts
              "seconds_per_iteration": history[-1]["seconds"] / max(1, len(history)),
              "budget": {"gradient": {"iterations": len(history), "seconds": budget_s,
                                      "rollouts_forward_equivalent": len(history) * cfg.batch},
                         "es": {"iterations": len(es_history), "seconds": es_history[-1]["seconds"] if es_history else 0,
                                "rollouts": es_history[-1]["rollouts"] if es_history else 0}},
              "gains": {f.label: pytree_to_dict(f.gains) for f in flights},
              "envelope": envelope_record}
    _write_folder(out, result, started, cfg, history, es_history, mc, flights, margins, es_raw)
    gains_files = "tuned_gains.json, es_gains.json" if baseline else "tuned_gains.json"
    print(f"wrote {out}/: {gains_files}, history.csv, comparison.md/json, heldout_metrics.npz, "
          f"figures in {time.perf_counter() - t0:.0f} s")
    return result


def _acceptance(stats, after):
    """The acceptance checks of the tuned gains against the paper's: (values, verdicts). A verdict is
    None where it cannot be tested (the paper gains lose nothing after an onset: nothing to halve)."""
    p, t = stats["paper"], stats["tuned"]
    halved = "within-budget losses after a fault's onset at least halved"
    checks = {
        halved: (after["tuned"], after["paper"]),
        "mean ∫‖ε‖² cut ≥ 30 %": 1 - t["mean_int_epsilon2"] / p["mean_int_epsilon2"],
        "effort ∫‖u_c‖² rise ≤ 20 %": t["mean_int_uc2"] / p["mean_int_uc2"] - 1,
        "κ₁, κ₂, κ₃ > 0 on every held-out rollout": min(t["kappa1_min"], t["kappa2_min"], t["kappa3"]),
        "no held-out rollout diverged or singular": t["diverged"] + t["singular"],
    }
    verdicts = {
        halved: None if after["paper"] == 0 and after["tuned"] == 0
        else after["tuned"] <= ACCEPTANCE["after_fault_cut"] * after["paper"],
        "mean ∫‖ε‖² cut ≥ 30 %": checks["mean ∫‖ε‖² cut ≥ 30 %"] >= ACCEPTANCE["tracking_cut"],
        "effort ∫‖u_c‖² rise ≤ 20 %": checks["effort ∫‖u_c‖² rise ≤ 20 %"] <= ACCEPTANCE["effort_rise"],
        "κ₁, κ₂, κ₃ > 0 on every held-out rollout": checks["κ₁, κ₂, κ₃ > 0 on every held-out rollout"] > 0,
        "no held-out rollout diverged or singular": checks["no held-out rollout diverged or singular"] == 0,
    }
    return checks, verdicts


def _best_of_many_evidence(mc, paper, raw, margins, cfg):
    """The evidence where gains could not help: every draw some flight lost after a fault's onset,
    tried with BEST_OF gain sets around the paper's and the tuned gains. Returns (sets, kept counts)."""
    codes = {label: np.asarray(outcome(s, mc.feasibility["budget_margin"], first_onset(mc.params),
                                       mc.resolutions[label].unresolved(s.success),
                                       mc.resolutions[label].regardless(len(s))))
             for label, s in mc.summaries.items()}
    lost_after = np.flatnonzero(np.any([c == 3 for c in codes.values()], axis=0))
    sets = random_gain_sets(from_gains(paper, margins), margins, BEST_OF // 2, seed=1) + random_gain_sets(
        dataclasses.replace(raw, log_k=None, log_tf=None), margins, BEST_OF // 2, seed=2)
    return sets, best_of_many(mc.params, lost_after, cfg.spec(), sets)


def _write_folder(out, result, started, cfg, history, es_history, mc, flights, margins, es_raw):
    """Every output into a temporary folder (with the training checkpoint), swapped in at the end: the
    folder holds only this run's checkpoint, since ``prepare_output`` claimed it before training."""
    gains = {f.label: f.gains for f in flights}
    with result_folder(out) as tmp:
        for name in ("checkpoint.json", "checkpoint.npz"):
            shutil.copy2(out / name, tmp / name)
        provenance = dict(command="uasnn tune", seed=cfg.seed, git_revision=started["git_revision"],
                          config=result["config"], spec=cfg.spec().to_dict(), weights=result["weights"],
                          objective=cfg.objective, heldout_seed=heldout_seed(cfg))
        flown = result["heldout"]["flights"]
        save_gains(tmp / "tuned_gains.json", gains["tuned"], result["envelope"], **provenance,
                   final_training_objective=history[-1]["loss"], heldout_objective=flown["tuned"]["objective"])
        if es_raw is not None:
            save_gains(tmp / "es_gains.json", gains["es_baseline"], None, **provenance, method="antithetic ES",
                       heldout_objective=flown["es_baseline"]["objective"])
            write_history(tmp / "es_history.csv", es_history)
        write_history(tmp / "history.csv", history)
        write_npz_atomic(tmp / "heldout_metrics.npz", **flight_arrays(mc))
        write_json(tmp / "comparison.json", result)
        write_text_atomic(tmp / "comparison.md", with_provenance(_markdown(result), started))
        write_json(tmp / "config.json", {**started, "config": result["config"], "weights": result["weights"]})
        _figures(tmp, history, gains["paper"], gains["tuned"], cfg)
        _budget_figure(tmp, history, es_history, cfg)


def _markdown(r):
    flights = list(r["heldout"]["flights"])
    mcs = r["heldout"]["montecarlo"]
    f = lambda v: "—" if v is None else f"{v:.4g}" if isinstance(v, float) else str(v)
    iv = lambda x: f"{x['rate']:.4f} [{x['interval_95'][0]:.4f}, {x['interval_95'][1]:.4f}]"
    lines = [f"# Gains on the held-out draws: {', '.join(flights)}", "",
             f"{r['heldout']['n']} held-out draws{' within the thrust budget' if r['heldout']['within_budget_only'] else ''}"
             f" (seed {r['heldout']['seed']}, disjoint from training). Training: {r['config']['iterations']} iterations "
             f"× batch {r['config']['batch']}, {r['config']['duration']:g} s rollouts, objective "
             f"`{r['config']['objective']}`, {r['seconds_per_iteration']:.1f} s per iteration "
             f"({r['train_wall_seconds']:.0f} s in all).", "",
             "## Success and fault penalty (95 % intervals)", "",
             "| flight | success | " + " | ".join(f"success, {t}" for t in FAULT_TYPES) + " | lost after a fault's onset: caused by it | lost regardless |",
             "|---|---|" + "---|" * (len(FAULT_TYPES) + 2)]
    for label in flights:
        wb = mcs["flights"][label]["within_budget"]
        lines.append(f"| {label} | {iv(wb['success'])} | " + " | ".join(iv(wb["success_by_fault_type"][t])
                                                                         for t in FAULT_TYPES)
                     + f" | {wb['lost_after_fault_onset']} | {wb['lost_after_onset_regardless']} |")
    lines += ["", "| flight | " + " | ".join(f"fault penalty, {t}" for t in FAULT_TYPES[1:]) + " |",
              "|---|" + "---|" * (len(FAULT_TYPES) - 1)]
    lines += fault_penalty_rows({label: mcs["flights"][label] for label in flights})
    lines += ["", "## Paired (same draws; exact McNemar)", "",
              "| pair | both kept | only first | only second | neither | p |", "|---|---|---|---|---|---|"]
    for pair, d in mcs["paired"].items():
        q = d["within_budget"]
        lines.append(f"| {pair} | {q['both']} | {q['only_first']} | {q['only_second']} | {q['neither']} | "
                     f"{q['mcnemar_p']:.3g} |")
    lines += _continuous_rows(r, flights, f)
    lines += ["", "## Acceptance (tuned vs paper)", "", "| criterion | value | verdict |", "|---|---|---|"]
    for k, v in r["acceptance"].items():
        value = v["value"]
        shown = f"{value[0]} vs {value[1]}" if isinstance(value, (list, tuple)) else f(value)
        verdict = "not testable (nothing to halve)" if v["holds"] is None else "holds" if v["holds"] else "fails"
        lines.append(f"| {k} | {shown} | **{verdict}** |")
    b = r["best_of_many"]
    lines += ["", f"Best of many: each of the {len(b['draws'])} draws lost after a fault's onset by some flight, flown "
              f"with {b['gain_sets']} gain sets around the paper and tuned gains: {b['saved_by_some_set']} kept by at "
              "least one set.", "",
              f"Budget: gradient {r['budget']['gradient']['iterations']} iterations in "
              f"{r['budget']['gradient']['seconds']:.0f} s; ES {r['budget']['es']['iterations']} iterations, "
              f"{r['budget']['es']['rollouts']} rollouts in {r['budget']['es']['seconds']:.0f} s (budget.png)."]
    g = r["gains"]
    lines += ["", "## Gains (per-axis diagonals x, y, z, φ, θ, ψ)", "", "| gain | " + " | ".join(g) + " |",
              "|---|" + "---|" * len(g)]
    for k in ("lam", "P", "K1", "K2", "K3", "K4"):
        lines.append(f"| {k} | " + " | ".join(", ".join(f"{x:.3g}" for x in g[label][k]) for label in g) + " |")
    if r["envelope"] is not None:
        lines += ["", f"Tuned envelope: k = {', '.join(f'{x:.3g}' for x in r['envelope']['k'])}; "
                  f"t_f = {', '.join(f'{x:.3g}' for x in r['envelope']['tf'])} s."]
    return "\n".join(lines) + "\n"


def _continuous_rows(r, flights, f):
    """The held-out continuous metrics table of comparison.md, one row per quantity."""
    lines = []
    rows = [("objective (CVaR-aggregated)", "objective"), ("mean ∫‖ε‖² dt", "mean_int_epsilon2"),
            ("mean ∫‖u_c‖² dt", "mean_int_uc2"), ("κ₁ min", "kappa1_min"), ("κ₂ min", "kappa2_min"),
            ("κ₃", "kappa3"), ("stiffness, steady state", "stiffness_nominal"),
            ("stiffness, max along the rollouts", "stiffness_max"), ("settled within 20 s", "settled_within_20s"),
            ("diverged", "diverged"), ("singular", "singular")]
    lines += ["", "## Continuous metrics", "", "| quantity | " + " | ".join(flights) + " |",
              "|---|" + "---|" * len(flights)]
    for label, key in rows:
        lines.append(f"| {label} | " + " | ".join(f(r["heldout"]["flights"][x][key]) for x in flights) + " |")
    for key, label in (("max_ratio", "max \\|e\\|/ρ"), ("settling_time_max", "settling time, worst axis (s)")):
        for q in ("p50", "p90", "p99"):
            lines.append(f"| {label} {q} | " + " | ".join(f(r["heldout"]["flights"][x][key][q]) for x in flights) + " |")
    return lines


def _budget_figure(out, history, es_history, cfg):
    """Training objective against the budget spent (rollouts and seconds) for the gradient run and ES."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    grad_x = {"rollouts": [(h["iteration"] + 1) * cfg.batch for h in history],
              "seconds": [h["seconds"] - history[0]["seconds"] for h in history]}
    es_x = {"rollouts": [h["rollouts"] for h in es_history], "seconds": [h["seconds"] for h in es_history]}
    for ax, key, label in ((axes[0], "rollouts", "rollouts (a rollout with its gradient counts once)"),
                           (axes[1], "seconds", "wall time after the first, compiling iteration (s)")):
        ax.plot(grad_x[key], [h["loss"] for h in history], label="gradient (Adam)")
        if es_history:
            ax.plot(es_x[key], [h["loss"] for h in es_history], label="antithetic ES (Adam)")
        ax.set_xlabel(label)
        ax.set_ylabel("objective on the iteration's training batch")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(out / "budget.png", dpi=110)
    plt.close(fig)


def _figures(out, history, paper, tuned, cfg):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    it = [h["iteration"] for h in history]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    axes[0].plot(it, [h["loss"] for h in history], label="objective (training batch)")
    axes[0].set_yscale("log")
    axes[0].set_xlabel("iteration")
    axes[0].set_ylabel("objective")
    axes[0].grid(alpha=0.3)
    for key in ("kappa1_min", "kappa2_min", "kappa3"):
        axes[1].plot(it, [h[key] for h in history], label=key)
    axes[1].plot(it, [h["stiffness_max"] / 10 for h in history], label="stiffness / 10")
    axes[1].axhline(0, color="k", lw=0.8)
    axes[1].set_xlabel("iteration")
    axes[1].legend()
    axes[1].grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "loss_curve.png", dpi=110)
    plt.close(fig)

    sc = paper_scenario("straight", "abrupt", current_amplitude=0.25, duration=cfg.duration)
    fig, axes = plt.subplots(2, 3, figsize=(12, 6), sharex=True)
    for label, g, c in (("paper gains", paper, "C0"), ("tuned gains", tuned, "C1")):
        r = simulate(sc, g, save_every=10)
        t, e, rho = np.asarray(r.trace.t), np.asarray(r.trace.e), np.asarray(r.trace.rho)
        lo, hi = (np.asarray(v) for v in band(sc.envelope, e[0]))
        for i, ax in enumerate(axes.flat):
            ax.plot(t, e[:, i], c, label=label)
            ax.plot(t, hi[i] * rho[:, i], "k--", lw=0.6)
            ax.plot(t, lo[i] * rho[:, i], "k--", lw=0.6)
            ax.set_title(f"e_{'xyzφθψ'[i]}")
            ax.grid(alpha=0.3)
    axes[0, 0].legend()
    for ax in axes[1]:
        ax.set_xlabel("t (s)")
    fig.suptitle("Straight line, abrupt fault, A = 0.25 m/s: paper vs tuned gains")
    fig.tight_layout()
    fig.savefig(out / "before_after.png", dpi=110)
    plt.close(fig)
