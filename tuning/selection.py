"""Gains selected by the counterexamples they keep, judged on fresh draws (docs/falsify.md, "Min–max
gains").

    python -m tuning.selection --from results/best_of_many_falsify_floor --first-seed 10 \\
        --out results/minimax_selection

One round of the min–max game with random search as the tuner: ``uasnn best-of-many --from`` a
falsification folder has flown its counterexamples under a family of gain sets, each satisfying
(26)'s static conditions by construction. The selection is the set that keeps the most of them —
kept at dt and at dt/5, with κ₁, κ₂, κ₃ > 0 along the rollout (ties: the first in the family). The
counterexamples it was chosen on are no evidence for it: it is judged beside the paper's, the tuned
and the gradient min–max gains by the random-floor adversary on seeds disjoint from the
falsification's (``--first-seed`` on) and on held-out within-budget draws (``minimax.judge``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from uasnn_jax import Gains, make_gains, paper_gains
from uasnn_jax.studies import Flight

from .minimax import EVAL_BUDGET, comparison_lines, judge
from .train import TuneConfig


def select_gains(folder):
    """(Gains, its label in the family, counterexamples it keeps, counterexamples) from a best-of-many
    folder: the set keeping the most draws at dt and dt/5 with κ > 0."""
    folder = Path(folder)
    with np.load(folder / "best_of_many.npz") as z:
        kept = z["kept"] & z["confirmed_at_fine_dt"] & (z["kappa_min"] > 0)
        labels, gains = z["gain_labels"], z["gains"]
    best = int(np.argmax(kept.sum(axis=0)))
    # best_of_many.npz's "gains" rows are in the order of Gains.parameter_names()
    chosen = make_gains(**{k: gains[best, i] for i, k in enumerate(Gains.parameter_names())})
    return chosen, str(labels[best]), int(kept[:, best].sum()), int(kept.shape[0])


def selection_study(source, out, gains_files, first_seed, seeds=10, budget=EVAL_BUDGET, margin=0.0, pool=16,
                    cfg=TuneConfig(), force=False, log=print):
    """Select from the best-of-many folder ``source``, judge the selection beside the paper's gains and
    the gains files ``gains_files`` ({label: path}), write ``out``."""
    from uasnn_jax.output import (load_gains, prepare_output, result_folder, run_metadata, save_gains,
                                  with_provenance, write_json, write_text_atomic)

    chosen, label, keeps, total = select_gains(source)
    flights = [Flight("paper", "tsppc", paper_gains())]
    flights += [Flight(name, "tsppc", load_gains(path)[0]) for name, path in gains_files.items()]
    flights.append(Flight("selected", "tsppc", chosen))
    out = prepare_output(out, force=force)
    started = run_metadata("python -m tuning.selection", source=str(source), gains_files=gains_files,
                           first_seed=first_seed, seeds=seeds, budget=budget, margin=margin, pool=pool,
                           heldout=cfg.heldout)
    log(f"selected {label}: keeps {keeps} of {total} counterexamples of {source}")
    result = {"source": str(source), "selected": {"label": label, "keeps": keeps, "of": total},
              **judge(flights, cfg, margin, pool, seeds, budget, first_seed=first_seed, log=log)}
    text = "\n".join([
        "# Gains selected by the counterexamples they keep", "",
        f"From [{source}]({Path('..') / Path(source).name}/report.md): of its gain family, `{label}` keeps the most "
        f"of its {total} counterexamples ({keeps}, at dt and dt/5, κ > 0); the tuned gains' and the paper's "
        "counts are in that report. Those draws chose it and are no evidence for it: below it is judged with "
        "the other gain sets on adversary seeds disjoint from them and on held-out draws.", ""]
        + comparison_lines(result)) + "\n"
    with result_folder(out) as tmp:
        save_gains(tmp / "selected_gains.json", chosen, command="python -m tuning.selection", source=str(source),
                   label=label)
        write_json(tmp / "selection.json", result)
        write_text_atomic(tmp / "report.md", with_provenance(text, started))
        write_json(tmp / "config.json", started)
    return result


def main(argv=None):
    import jax

    from uasnn_jax import configure_compilation_cache

    jax.config.update("jax_enable_x64", True)  # float64, as the uasnn command
    configure_compilation_cache()
    ap = argparse.ArgumentParser(prog="python -m tuning.selection", description=__doc__.split("\n\n")[0])
    ap.add_argument("--from", dest="source", required=True, help="a `uasnn best-of-many` result folder")
    ap.add_argument("--gains", action="append", default=[], metavar="LABEL=FILE",
                    help="a TSPPC gains file judged beside the selection (repeatable; default: "
                         "tuned=results/tuning/tuned_gains.json, minimax=results/minimax/minimax_gains.json)")
    ap.add_argument("--first-seed", type=int, required=True,
                    help="the adversary's first seed: past the seeds of the falsification the family was chosen on")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--budget", type=int, default=EVAL_BUDGET, help="screened draws per seed")
    ap.add_argument("--out", default="results/minimax_selection")
    ap.add_argument("--force", action="store_true")
    args = ap.parse_args(argv)
    pairs = args.gains or ["tuned=results/tuning/tuned_gains.json", "minimax=results/minimax/minimax_gains.json"]
    bad = [p for p in pairs if "=" not in p]
    if bad:
        ap.error(f"--gains: expects LABEL=FILE, got {bad[0]!r}")
    if args.first_seed < 0 or args.seeds < 1 or args.budget < 1:
        ap.error("--first-seed must be ≥ 0, --seeds and --budget ≥ 1")
    result = selection_study(args.source, args.out, dict(p.split("=", 1) for p in pairs), args.first_seed,
                             args.seeds, args.budget, force=args.force, log=lambda t: print(t, flush=True))
    print(json.dumps(result["selected"]))


if __name__ == "__main__":
    main()
