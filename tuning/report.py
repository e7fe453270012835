"""``uasnn tune``: train, then compare paper vs tuned gains on the held-out set."""

from __future__ import annotations

import shutil
import time

import jax
import jax.numpy as jnp
import numpy as np

from uasnn_jax import Summary, band, initial_envelope_ratio, paper_gains, paper_scenario, run_rollouts, simulate
from uasnn_jax.analysis import percentiles
from uasnn_jax.output import (prepare_output, pytree_to_dict, result_folder, run_metadata, save_gains, write_json,
                              write_text_atomic)

from .objective import ObjectiveWeights, aggregate, nominal_stiffness, reference_values, scenario_losses
from .params import Margins, to_gains
from .train import TuneConfig, evaluate_scenarios, train, write_history

ACCEPTANCE = {"objective_cut": 0.30, "tracking_cut": 0.30, "effort_rise": 0.20}


def _stats(gains, rollouts, scenarios, reference, weights, lost_by_both):
    summary = Summary.of(rollouts)
    start = jax.vmap(initial_envelope_ratio)(scenarios)
    terms, total = scenario_losses(jax.tree_util.tree_map(jnp.asarray, rollouts.metrics), reference, start, weights,
                                   nominal_stiffness(gains, scenarios))
    weight = {"track": weights.track, "effort": weights.effort, "saturation": weights.saturation,
              "barrier": weights.barrier, "kappa": weights.kappa, "stiffness": weights.stiffness}
    pct = lambda x: percentiles(x, (50, 90, 99))
    m = summary.metrics
    return {
        "objective": float(aggregate(jnp.asarray(total), weights)),
        "objective_mean": float(jnp.mean(total)),
        # the same objective without the held-out scenarios that both gain sets lose
        "objective_without_lost_by_both": float(aggregate(jnp.asarray(total)[~lost_by_both], weights)),
        "weighted_terms_mean": {k: float(weight[k] * jnp.mean(v)) for k, v in terms.items()},
        "mean_int_epsilon2": float(np.mean(m.int_epsilon2)),
        "mean_int_uc2": float(np.mean(m.int_uc2)),
        "envelope_kept_rate": float(summary.success.mean()),
        "max_ratio": pct(m.max_ratio),
        "settling_time_max": pct(summary.settling_time_max),
        "saturation_fraction": pct(summary.saturation_fraction),
        "kappa1_min": float(np.min(m.kappa1_min)),
        "kappa2_min": float(np.min(m.kappa2_min)),
        "kappa3": float(np.min(m.kappa3)),
        "stiffness_max": float(np.max(m.stiffness)),
        "stiffness_nominal": float(nominal_stiffness(gains, scenarios)),
        "diverged": int(np.sum(summary.status.diverged)),
        "singular": int(np.sum(summary.status.singular)),
    }


def tune_study(cfg: TuneConfig, out="results/tuning", resume=False, weights=ObjectiveWeights(), margins=Margins(),
               force=False):
    out = prepare_output(out, force=force or resume)
    t0 = time.perf_counter()
    started = run_metadata("uasnn tune")  # the revision and time the run started from
    raw, history = train(cfg, out, weights=weights, margins=margins, resume=resume)
    train_s = time.perf_counter() - t0
    tuned = to_gains(raw, margins)
    paper = paper_gains()
    envelope = ({"k": np.exp(np.asarray(raw.log_k)), "tf": np.exp(np.asarray(raw.log_tf))}
                if raw.log_k is not None else None)
    print(f"evaluating paper and tuned gains on {cfg.heldout} held-out scenarios", flush=True)
    held, _ = evaluate_scenarios(cfg, raw)
    ro_paper = run_rollouts(held, paper, chunk_size=128)
    ro_tuned = run_rollouts(held, tuned, chunk_size=128)
    reference = {k: float(np.mean(v)) for k, v in reference_values(ro_paper.metrics).items()}
    lost_by_both = ~Summary.of(ro_paper).success & ~Summary.of(ro_tuned).success
    stats = {"paper": _stats(paper, ro_paper, held, reference, weights, lost_by_both),
             "tuned": _stats(tuned, ro_tuned, held, reference, weights, lost_by_both)}
    p, t = stats["paper"], stats["tuned"]
    checks = {
        "objective cut ≥ 30 %": 1 - t["objective"] / p["objective"],
        "mean ∫‖ε‖² cut ≥ 30 %": 1 - t["mean_int_epsilon2"] / p["mean_int_epsilon2"],
        "effort ∫‖u_c‖² rise ≤ 20 %": t["mean_int_uc2"] / p["mean_int_uc2"] - 1,
        "envelope kept at least as often": t["envelope_kept_rate"] - p["envelope_kept_rate"],
        "κ₁, κ₂, κ₃ > 0 on every held-out rollout": min(t["kappa1_min"], t["kappa2_min"], t["kappa3"]),
        "no held-out rollout diverged or singular": t["diverged"] + t["singular"],
    }
    verdicts = {
        "objective cut ≥ 30 %": checks["objective cut ≥ 30 %"] >= ACCEPTANCE["objective_cut"],
        "mean ∫‖ε‖² cut ≥ 30 %": checks["mean ∫‖ε‖² cut ≥ 30 %"] >= ACCEPTANCE["tracking_cut"],
        "effort ∫‖u_c‖² rise ≤ 20 %": checks["effort ∫‖u_c‖² rise ≤ 20 %"] <= ACCEPTANCE["effort_rise"],
        "envelope kept at least as often": checks["envelope kept at least as often"] >= 0,
        "κ₁, κ₂, κ₃ > 0 on every held-out rollout": checks["κ₁, κ₂, κ₃ > 0 on every held-out rollout"] > 0,
        "no held-out rollout diverged or singular": checks["no held-out rollout diverged or singular"] == 0,
    }
    result = {"config": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
              "weights": {k: getattr(weights, k) for k in weights.__dataclass_fields__},
              "heldout": stats, "acceptance": {k: {"value": checks[k], "holds": verdicts[k]} for k in checks},
              "train_seconds": history[-1]["seconds"],
              "train_wall_seconds": train_s,  # with compilation and the reference rollouts
              "lost_by_both": int(lost_by_both.sum()),
              "seconds_per_iteration": history[-1]["seconds"] / max(1, len(history)),
              "gains": {"paper": pytree_to_dict(paper), "tuned": pytree_to_dict(tuned)}}
    # every output into a temporary folder (with the checkpoint), swapped in at the end
    with result_folder(out, force=True) as tmp:
        for name in ("checkpoint.json", "checkpoint.npz"):
            shutil.copy2(out / name, tmp / name)
        save_gains(tmp / "tuned_gains.json", tuned, envelope, command="uasnn tune", seed=cfg.seed,
                   git_revision=started["git_revision"], config=result["config"], spec=cfg.spec().to_dict(),
                   weights=result["weights"], final_training_objective=history[-1]["loss"],
                   heldout_objective=stats["tuned"]["objective"])
        write_history(tmp / "history.csv", history)
        write_json(tmp / "comparison.json", result)
        write_text_atomic(tmp / "comparison.md", _markdown(result))
        write_json(tmp / "config.json", {**started, "config": result["config"], "weights": result["weights"]})
        _figures(tmp, history, paper, tuned, cfg)
    print(f"wrote {out}/tuned_gains.json, history.csv, comparison.md/json, loss_curve.png, before_after.png "
          f"in {time.perf_counter() - t0:.0f} s")
    return result


def _markdown(r):
    rows = [("objective (held-out, CVaR-aggregated)", "objective"),
            (f"objective without the {r['lost_by_both']} scenarios both gain sets lose", "objective_without_lost_by_both"),
            ("mean ∫‖ε‖² dt", "mean_int_epsilon2"),
            ("mean ∫‖u_c‖² dt", "mean_int_uc2"), ("envelope-kept rate", "envelope_kept_rate"),
            ("κ₁ min", "kappa1_min"), ("κ₂ min", "kappa2_min"), ("κ₃", "kappa3"),
            ("stiffness, steady state dt·(2/ρ_∞)·max gain", "stiffness_nominal"),
            ("stiffness, max along the rollouts", "stiffness_max"), ("diverged", "diverged"), ("singular", "singular")]
    f = lambda v: "—" if v is None else f"{v:.4g}" if isinstance(v, float) else str(v)
    lines = ["# Paper gains vs tuned gains (held-out set)", "",
             f"{r['config']['heldout']} held-out scenarios (a key disjoint from training); training: "
             f"{r['config']['iterations']} iterations × batch {r['config']['batch']}, "
             f"{r['config']['duration']:g} s rollouts, {r['seconds_per_iteration']:.1f} s per iteration.", "",
             "| quantity | paper (Table 4) | tuned |", "|---|---|---|"]
    for label, key in rows:
        lines.append(f"| {label} | {f(r['heldout']['paper'][key])} | {f(r['heldout']['tuned'][key])} |")
    for key, label in (("max_ratio", "max \\|e\\|/ρ"), ("settling_time_max", "settling time, worst axis (s)"),
                       ("saturation_fraction", "saturation fraction")):
        for q in ("p50", "p90", "p99"):
            lines.append(f"| {label} {q} | {f(r['heldout']['paper'][key][q])} | {f(r['heldout']['tuned'][key][q])} |")
    for term in r["heldout"]["paper"]["weighted_terms_mean"]:
        lines.append(f"| objective term: {term} (weighted, mean) | {f(r['heldout']['paper']['weighted_terms_mean'][term])} "
                     f"| {f(r['heldout']['tuned']['weighted_terms_mean'][term])} |")
    lines += ["", "## Acceptance", "", "| criterion | value | verdict |", "|---|---|---|"]
    for k, v in r["acceptance"].items():
        lines.append(f"| {k} | {f(v['value'])} | **{'holds' if v['holds'] else 'fails'}** |")
    g = r["gains"]
    lines += ["", "## Gains (per-axis diagonals x, y, z, φ, θ, ψ)", "", "| gain | paper | tuned |", "|---|---|---|"]
    for k in ("lam", "P", "K1", "K2", "K3", "K4"):
        lines.append(f"| {k} | {g['paper'][k][0]:g} I | {', '.join(f'{x:.3g}' for x in g['tuned'][k])} |")
    return "\n".join(lines) + "\n"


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
