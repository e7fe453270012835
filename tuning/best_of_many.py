"""Best of many gains, draw by draw: is a loss the gains' fault or the draw's? (docs/tuning.md)

For each draw a study lost after a fault's onset within the thrust budget — the draws a Monte Carlo
folder's TSPPC flights lost (outcome ``after_fault``), or a falsification folder's verified
counterexamples (``uasnn falsify``'s counterexamples.json) — fly the same draw
under many gain sets that satisfy the static conditions of (26) by construction (``to_gains``):
the study's own gains and random sets around them, log-normal in the raw parameters at several
spreads. A draw that no set keeps is lost to the draw (the thrusters), not to the gains; a draw
that some set keeps is one that tuning could in principle save, and every such rescue is checked
at dt / 5 (a verdict of the simulator is only as good as its step) and against κ₁, κ₂, κ₃ > 0.

All sets of all draws fly as one batch with one gain set per scenario (``run_rollouts`` with
(n, 6) gains): the draw's scenario repeated once per set.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
import zipfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from uasnn_jax import Summary, make_gains, run_rollouts, stack_gains
from uasnn_jax.physics import AXES
from uasnn_jax.output import flight_array, load_spec, prepare_output, result_folder, run_metadata, with_provenance, write_json, write_npz_atomic, write_text_atomic
from uasnn_jax.sim import scenario_of_draw
from uasnn_jax.studies import RESOLVE_FACTOR, TAXONOMY, Flight, first_onset

from .params import Margins, from_gains, to_gains

SCALES = (0.5, 1.0, 2.0)  # spreads of the raw parameters (≈ gains × e^±scale at one standard deviation)
AFTER_FAULT = TAXONOMY.index("after_fault")


def random_gain_sets(raw, margins, n, scale=0.5, seed=0):
    """n gain sets around ``raw`` (log-normal perturbations of the raw parameters with standard
    deviation ``scale``), each satisfying the static parts of (26) with ``margins``."""
    flat, unravel = ravel_pytree(dataclasses.replace(raw, log_k=None, log_tf=None))
    key = jax.random.PRNGKey(seed)
    return [to_gains(unravel(flat + scale * jax.random.normal(jax.random.fold_in(key, i), flat.shape)), margins)
            for i in range(n)]


def gain_family(centres, per_centre, scales=SCALES, margins=Margins(), seed=0):
    """The centres themselves, then ``per_centre`` random sets around each, spread evenly over
    ``scales``. Returns (list of Gains, list of labels such as 'tuned ±1.0 #3')."""
    sets, labels = [], []
    for label, gains in centres.items():
        sets.append(gains)
        labels.append(label)
    for c, (label, gains) in enumerate(centres.items()):
        raw = from_gains(gains, margins)
        for s, scale in enumerate(scales):
            count = per_centre // len(scales) + (s < per_centre % len(scales))
            sets += random_gain_sets(raw, margins, count, scale, seed=seed + 1000 * c + s)
            labels += [f"{label} ±{scale:g} #{i}" for i in range(count)]
    return sets, labels


def _fly(params, rows, spec, gain_sets, envelope=None, chunk_size=128, progress=None):
    """Draw ``rows[j]`` of ``params`` under ``gain_sets[j]``, for every j, in one batch: a Summary."""
    build = functools.partial(scenario_of_draw, spec=spec, controller="tsppc")
    scenarios = jax.vmap(build)({k: jnp.asarray(np.asarray(v)[rows]) for k, v in params.items()})
    scenarios = Flight("best_of_many", "tsppc", gain_sets[0], envelope).scenarios(scenarios)
    return Summary.of(run_rollouts(scenarios, stack_gains(gain_sets), chunk_size=chunk_size, progress=progress))


def fly_each_draw(params, indices, spec, gain_sets, envelope=None, chunk_size=128, progress=None):
    """Every draw of ``indices`` under every gain set: a Summary of len(indices) × len(gain_sets)
    rollouts, draw-major (row d·G + g is draw d under set g)."""
    rows = np.repeat(np.asarray(indices), len(gain_sets))
    return _fly(params, rows, spec, list(gain_sets) * len(indices), envelope, chunk_size, progress)


def best_of_many(params, indices, spec, gain_sets, envelope=None):
    """For each draw in ``indices``: how many of ``gain_sets`` keep the envelope?
    Returns {index: number of sets that keep it}."""
    if len(indices) == 0:
        return {}
    kept = fly_each_draw(params, indices, spec, gain_sets, envelope).success.reshape(len(indices), -1)
    return {int(i): int(k) for i, k in zip(indices, kept.sum(axis=1))}


def _rescues_confirmed(params, indices, spec, gain_sets, kept, envelope, cap, chunk_size, progress):
    """For each draw, up to ``cap`` of the sets that kept it, flown again at dt / RESOLVE_FACTOR:
    (draws, sets) bool, True where the finer step confirms the rescue (False where not rerun)."""
    fine = dataclasses.replace(spec, dt=spec.dt / RESOLVE_FACTOR)
    confirmed = np.zeros_like(kept)
    pairs = [(d, s) for d in range(len(indices)) for s in np.flatnonzero(kept[d])[:cap]]
    if not pairs:
        return confirmed, 0
    rows = np.asarray([indices[d] for d, _ in pairs])
    s = _fly(params, rows, fine, [gain_sets[j] for _, j in pairs], envelope, chunk_size, progress)
    for (d, j), ok in zip(pairs, s.success):
        confirmed[d, j] = ok
    return confirmed, len(pairs)


def read_montecarlo_folder(source):
    """(spec, config, arrays) of a ``uasnn montecarlo`` result folder, checked: spec.json equal to the
    spec its config.json recorded, metrics.npz readable with the draws' and every TSPPC flight's
    arrays, all of one length. Any problem is a ValueError naming the file."""
    source = Path(source)
    spec = load_spec(source / "spec.json")
    config_path, npz_path = source / "config.json", source / "metrics.npz"
    try:
        config = json.loads(config_path.read_text())
    except (OSError, json.JSONDecodeError, RecursionError) as exc:
        raise ValueError(f"{config_path}: not a readable JSON object ({exc})") from None
    if not isinstance(config, dict) or not isinstance(config.get("flights"), list) or "spec" not in config:
        raise ValueError(f"{config_path}: not a Monte Carlo config (expected its 'spec' and 'flights')")
    if config["spec"] != json.loads(json.dumps(spec.to_dict())):
        raise ValueError(f"{source / 'spec.json'}: differs from the spec recorded in {config_path}; the folder was "
                         "edited after the run, so its metrics are not of this spec")
    try:
        with np.load(npz_path) as npz:
            data = {k: np.asarray(npz[k]) for k in npz.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{npz_path}: not a readable metrics.npz ({exc})") from None
    labels = [f.get("label") for f in config["flights"] if isinstance(f, dict) and f.get("controller") == "tsppc"]
    needed = ["param_fault_type", "param_fault_onset", "budget_margin"]
    try:
        arrays = {k: data[k] for k in needed} | {f"{label} outcome": flight_array(data, label, "outcome")
                                                 for label in labels}
    except KeyError as exc:
        raise ValueError(f"{npz_path}: missing array {exc}") from None
    lengths = {k: len(v) for k, v in arrays.items()}
    if len(set(lengths.values())) > 1:
        raise ValueError(f"{npz_path}: arrays of different lengths {lengths}")
    return spec, config, data


def read_falsification_folder(source):
    """(spec, draws, records) of a ``uasnn falsify`` result folder: counterexamples.json's spec and its
    verified counterexamples (draws as arrays, one row each) of a TSPPC search. Any problem is a
    ValueError naming the file."""
    from uasnn_jax.sim import SamplerSpec

    path = Path(source) / "counterexamples.json"
    try:
        data = json.loads(path.read_text())
        spec = SamplerSpec.from_dict(data["spec"], where=str(path))
        controller, found = data["controller"], data["counterexamples"]
        draws = {k: np.stack([np.asarray(c["draw"][k]) for c in found]) for k in found[0]["draw"]} if found else {}
    except (OSError, json.JSONDecodeError, RecursionError, KeyError, TypeError, IndexError, ValueError) as exc:
        raise ValueError(f"{path}: not a falsification's counterexamples file ({exc})") from None
    if controller != "tsppc":
        raise ValueError(f"{path}: counterexamples of {controller!r}; best of many varies TSPPC's gains")
    return spec, draws, found


def lost_after_onset(data, config):
    """(indices, {flight label: bool (n,)}) of the draws some TSPPC flight of a Monte Carlo result
    folder (its metrics.npz ``data`` and config.json ``config``) lost after a fault's onset within
    the budget (outcome 'after_fault')."""
    labels = [f["label"] for f in config["flights"] if f["controller"] == "tsppc" and f.get("law", "tsppc") == "tsppc"]
    lost = {label: flight_array(data, label, "outcome") == AFTER_FAULT for label in labels}
    return np.flatnonzero(np.any(list(lost.values()), axis=0)), lost


def _source_kind(source) -> str:
    """"falsification" (a counterexamples.json) or "montecarlo" (a metrics.npz): what ``--from`` holds."""
    if (source / "counterexamples.json").exists():
        return "falsification"
    if (source / "metrics.npz").exists():
        return "montecarlo"
    raise ValueError(f"--from {source}: neither a Monte Carlo folder (metrics.npz) nor a falsification folder "
                     "(counterexamples.json)")


def _source_draws(source, kind):
    """(spec, draw parameters, indices, {label: lost (n,)}, budget margins (n,), centres) of a Monte
    Carlo folder (the draws its TSPPC flights lost after a fault's onset; centres: those flights'
    gains) or of a falsification folder (its counterexamples; centre: the gains it searched)."""
    from uasnn_jax import paper_gains
    from uasnn_jax.output import load_gains

    if kind == "falsification":
        spec, params, found = read_falsification_folder(source)
        gains_file = json.loads((source / "config.json").read_text()).get("gains_file")
        label = "tsppc" if gains_file is None else f"tsppc@{Path(gains_file).stem}"
        centres = {label: paper_gains() if gains_file is None else load_gains(gains_file)[0]}
        n = len(found)
        return (spec, params, np.arange(n), {label: np.ones(n, bool)},
                np.asarray([c["budget_margin"] for c in found], float), centres)
    spec, config, data = read_montecarlo_folder(source)
    params = {k[len("param_"):]: data[k] for k in data if k.startswith("param_")}
    indices, lost = lost_after_onset(data, config)
    centres = {f["label"]: make_gains(**f["gains"])
               for f in config["flights"] if f["controller"] == "tsppc" and f.get("law", "tsppc") == "tsppc"}
    return spec, params, indices, lost, np.asarray(data["budget_margin"]), centres


def run_best_of_many(source, out, per_centre=1024, force=False, confirm_cap=64, chunk_size=128, seed=0,
                     margins=Margins(), extra_gains=()):
    """The study on a result folder ``source``: a Monte Carlo's (``uasnn montecarlo``: the draws its
    TSPPC flights lost after a fault's onset) or a falsification's (``uasnn falsify``: its verified
    counterexamples). Each draw is flown with the folder's TSPPC gains, the gains files
    ``extra_gains`` and ``per_centre`` random sets around each; rescues confirmed at dt / 5. Writes
    ``out``/ (best_of_many.json, best_of_many.npz, report.md, config.json)."""
    from uasnn_jax.output import load_gains

    source = Path(source)
    kind = _source_kind(source)
    spec, params, indices, lost, budget_margin, centres = _source_draws(source, kind)  # every input read before the output
    for path in extra_gains:
        centres[f"tsppc@{Path(path).stem}"] = load_gains(path)[0]
    out = prepare_output(out, force)
    t0 = time.perf_counter()
    started = run_metadata("uasnn best-of-many", source=str(source), per_centre=per_centre, seed=seed,
                           scales=list(SCALES), confirm_cap=confirm_cap, extra_gains=[str(p) for p in extra_gains],
                           margins={k: float(getattr(margins, k)) for k in ("kappa1_static", "kappa3")})
    sets, labels = gain_family(centres, per_centre, margins=margins, seed=seed)
    print(f"{len(indices)} draws lost after a fault's onset × {len(sets)} gain sets", flush=True)

    def progress(done, total, seconds):
        eta = (total - done) * seconds / done if done else float("nan")
        print(f"  {done}/{total} rollouts ({seconds:.0f} s, ETA {eta:.0f} s)", flush=True)

    draws, arrays = [], {"gain_labels": np.asarray(labels), "indices": indices}
    if len(indices):
        s = fly_each_draw(params, indices, spec, sets, chunk_size=chunk_size, progress=progress)
        shape = (len(indices), len(sets))
        kept = s.success.reshape(shape)
        after = np.asarray(s.metrics.max_ratio_after_onset).reshape(shape)
        kappa = np.minimum(np.minimum(s.metrics.law.kappa1_min, s.metrics.law.kappa2_min), s.metrics.law.kappa3).reshape(shape)
        saturation = np.asarray(s.saturation_fraction).reshape(shape)
        print(f"confirming rescues at dt/{RESOLVE_FACTOR} (at most {confirm_cap} per draw)", flush=True)
        confirmed, rerun = _rescues_confirmed(params, indices, spec, sets, kept, None, confirm_cap, chunk_size,
                                              progress)
        arrays.update(kept=kept, max_ratio_after_onset=after, kappa_min=kappa, saturation_fraction=saturation,
                      t_end=np.asarray(s.status.t_end).reshape(shape), confirmed_at_fine_dt=confirmed,
                      gains=np.stack([np.stack([np.asarray(getattr(g, k)) for k in g.parameter_names()])
                                      for g in sets]))
        draws = _draw_records(indices, lost, params, budget_margin, s, arrays, labels, centres, confirm_cap)
    result = {"source": str(source), "kind": kind, "gain_sets": len(sets), "centres": list(centres), "scales": list(SCALES),
              "per_centre": per_centre, "draws": draws, "seconds": time.perf_counter() - t0,
              "saved_by_some_set": int(sum(d["rescues_confirmed_at_fine_dt"] > 0 for d in draws))}
    with result_folder(out, force) as tmp:  # the folder prepare_output claimed
        write_json(tmp / "best_of_many.json", result)
        write_npz_atomic(tmp / "best_of_many.npz", **arrays)
        write_text_atomic(tmp / "report.md", with_provenance(_markdown(result), started))
        write_json(tmp / "config.json", {**started, "spec": spec.to_dict(), "seconds": result["seconds"]})
    print(f"wrote {out}/: best_of_many.json/npz, report.md, config.json in {result['seconds']:.0f} s")
    return result


def _draw_records(indices, lost, params, margin, s, arrays, labels, centres, confirm_cap):
    """One record per lost draw: which flights lost it, its margin and fault, how many gain sets kept it
    (and kept it with κ > 0, confirmed at dt / 5), how it was lost, and the set that did best."""
    shape = (len(indices), len(labels))
    kept, after, kappa = arrays["kept"], arrays["max_ratio_after_onset"], arrays["kappa_min"]
    saturation, t_end, confirmed = arrays["saturation_fraction"], arrays["t_end"], arrays["confirmed_at_fine_dt"]
    draws = []
    onset = first_onset(params)
    for d, i in enumerate(indices):
        reached = after[d] > 0  # the set's rollout was still alive at the first fault's onset
        survived = t_end[d][reached] - onset[i]  # how long it kept the envelope after the onset
        best = int(np.argmax(np.where(kept[d], np.inf, np.where(reached, t_end[d], -np.inf))))
        draws.append({
            "index": int(i), "lost_by": [label for label, m in lost.items() if m[i]],
            "budget_margin": float(margin[i]),
            "fault": {k: float(params[f"fault_{k}"][i]) for k in ("type", "thruster", "onset", "severity")},
            "second_fault_type": int(params["second_fault_type"][i]),
            "sets_keeping_it": int(kept[d].sum()),
            "sets_losing_it_before_onset": int((~reached).sum()),
            "sets_keeping_it_with_kappa_positive": int((kept[d] & (kappa[d] > 0)).sum()),
            "rescues_rerun_at_fine_dt": int(min(kept[d].sum(), confirm_cap)),
            "rescues_confirmed_at_fine_dt": int(confirmed[d].sum()),
            "how_lost": {k: int((~kept[d] & getattr(s.status, k).reshape(shape)[d]).sum())
                         for k in ("violated", "singular", "diverged")},
            "axis_out": {a: int(n) for a, n in zip(AXES, np.asarray(s.status.axis_out).reshape(shape + (6,))[d].sum(0))},
            "t_end_range": [float(np.min(t_end[d])), float(np.max(t_end[d]))],
            "kept_after_onset_s": {"median": float(np.median(survived)) if survived.size else None,
                                   "longest": float(np.max(survived)) if survived.size else None},
            "centres_keeping_it": [label for c, label in enumerate(centres) if kept[d, c]],
            "best_set": labels[best],  # a set that kept it, else the one that kept the envelope longest
            "saturation_fraction": {"flights": {label: float(saturation[d, labels.index(label)]) for label in centres},
                                    "median_over_sets": float(np.median(saturation[d]))},
        })
    return draws


def _seconds(kept):
    return "—" if kept["median"] is None else f"{kept['median']:.1f} s / {kept['longest']:.1f} s"


def _markdown(r):
    lines = [f"# Best of many gains on {r['source']}", "",
             ("Each verified counterexample of the falsification (lost after the fault's onset within the budget "
              "margin, its fault-free twin kept, at dt and dt/5)" if r.get("kind") == "falsification" else
              "Each draw that a TSPPC flight lost after a fault's onset within the thrust budget") + ", flown with "
             f"{r['gain_sets']} gain sets: the centres' gains ({', '.join(r['centres'])}) and {r['per_centre']} random "
             f"sets around each (raw-parameter spreads {', '.join(f'±{s:g}' for s in r['scales'])}), all satisfying the "
             "static conditions of (26). A rescue counts when the finer step dt/5 confirms it.", "",
             "| draw | lost by | kept by | budget margin | fault (type, thruster, onset, severity) | sets keeping it | "
             "with κ > 0 | confirmed at dt/5 | lost before the onset | envelope kept after the onset, median / longest | "
             "saturated share (flights) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for d in r["draws"]:
        f = d["fault"]
        sat = ", ".join(f"{v:.2f}" for v in d["saturation_fraction"]["flights"].values())
        lines.append(f"| {d['index']} | {', '.join(d['lost_by'])} | {', '.join(d['centres_keeping_it']) or '—'} | "
                     f"{d['budget_margin']:.4f} | "
                     f"{int(f['type'])}, {int(f['thruster']) + 1}, {f['onset']:.1f} s, {f['severity']:.3f} | "
                     f"{d['sets_keeping_it']}/{r['gain_sets']} | {d['sets_keeping_it_with_kappa_positive']} | "
                     f"{d['rescues_confirmed_at_fine_dt']}/{d['rescues_rerun_at_fine_dt']} | "
                     f"{d['sets_losing_it_before_onset']} | {_seconds(d['kept_after_onset_s'])} | {sat} |")
    lines += ["", f"Draws kept by at least one gain set (confirmed at dt/5): {r['saved_by_some_set']} of "
              f"{len(r['draws'])}. Wall time {r['seconds']:.0f} s."]
    return "\n".join(lines) + "\n"
