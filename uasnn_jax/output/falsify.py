"""``uasnn falsify``'s result folder: report.md, summary.json, runs.json and counterexamples.json (which
``uasnn simulate --scenario`` replays)."""

from __future__ import annotations

from .records import result_folder, with_provenance, write_json, write_text_atomic


def render_report(result: dict, label: str) -> str:
    s, budget = result["summary"], result["budget_forward_equivalents"]
    pool = result.get("pool", 1)
    drawn = (f"the lowest-margin faulty draws ≥ the margin among {pool}× as many sampler draws" if pool > 1
             else "sampler draws with a fault and a margin ≥ the margin")
    ratio = result["cost_ratio"]
    ascent = ("" if not result["refine"] else
              f", then its {result['refine']} nearest misses × {result['iterations']} Adam iterations up the "
              f"robustness's gradient (every iterate within the margin; a gradient costing {ratio:.1f} forward "
              "rollouts, measured)")
    charged = result.get("margin_ratio") is not None
    lines = [f"# Falsification of {label}: margin ≥ {result['margin']:g}", "",
             f"Per seed, the gradient method: {result['starts']} starts ({drawn}), each moved {result['descent']} "
             f"times down the budget margin's gradient to the lowest margin still within the required one and "
             f"flown once{ascent}; "
             f"{budget:.0f} forward-equivalents of rollouts and gradients in all. Random search flies as many draws "
             "with a fault and a margin ≥ the margin" + (f"; random-floor as many draws screened like the "
                                                         f"gradient's starts (pool {pool})" if pool > 1 else "")
             + f"; CMA-ES (when run) {result.get('cmaes_starts', result['starts'])} independent searches from such "
             "starts, at the same cost.",
             "",
             ("The margin work (a JAX budget LP per draw the screening examined, and the gradient's descent) flies "
              f"no rollout; the last column charges it too: a margin costs {result['margin_ratio']:.3f} forward "
              f"rollouts (measured: {1e3 * result['margin_seconds']:.2f} ms against "
              f"{1e3 * result['rollout_seconds']:.1f} ms), the descent its measured seconds."
              if charged else "The margin work (screening, the gradient's descent) flies no rollout and is not "
              "charged."), "",
             "| method | seeds falsified (95 % interval) | median cost to the first | counterexamples | distinct | "
             "forward-equivalents per counterexample |" + (" … with the margin work charged |" if charged else ""),
             "|---|---|---|---|---|---|" + ("---|" if charged else "")]
    for method, m in s.items():
        first = "—" if m["median_cost_to_first"] is None else f"{m['median_cost_to_first']:.0f}"
        lo, hi = m["falsified_interval_95"]
        per = "—" if not m["counterexamples"] else f"{m['per_counterexample']:.0f}"
        row = (f"| {method} | {m['falsified']}/{m['seeds']} ({lo:.2f}–{hi:.2f}) | {first} | {m['counterexamples']} | "
               f"{m['distinct']} | {per} |")
        if charged:
            row += " — |" if not m["counterexamples"] else f" {m['per_counterexample_charged']:.0f} |"
        lines.append(row)
    phases = [c.get("phase") for r in result["runs"]["gradient"] for c in r["counterexamples"]]
    if phases:
        lines += ["", f"The gradient method's counterexamples by phase: {phases.count('descent')} from the flight of "
                      f"the descended starts ({result['starts']} forward rollouts per seed), {phases.count('ascent')} "
                      f"from the ascent ({budget - result['starts']:.0f} forward-equivalents per seed)."]
    found = [c for runs in result["runs"].values() for r in runs for c in r["counterexamples"]]
    if not found:
        lines += ["", f"None found at margin ≥ {result['margin']:g} in {budget:.0f} forward-equivalents × "
                      f"{s['gradient']['seeds']} seeds per method: a search result, not a proof."]
    else:
        lines += ["", "## Counterexamples (verified: numpy LP margin, fault-free twin kept, verdict at dt/5)", "",
                  "| method | fault | thruster | onset (s) | severity | margin | left at (s) | axes | twin max ratio |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for method, runs in result["runs"].items():
            for r in runs:
                for c in r["counterexamples"]:
                    d = c["draw"]
                    lines.append(f"| {method} | {d['fault_type']} | {d['fault_thruster'] + 1} | {d['fault_onset']:.1f} | "
                                 f"{d['fault_severity']:.2f} | {c['budget_margin']:.4f} | {c['t_end']:.2f} | "
                                 f"{c['axes_out']} | {c['twin_max_ratio']:.3f} |")
    return "\n".join(lines) + "\n"


def write_falsification(result: dict, out, label: str, metadata: dict):
    """results of ``uasnn falsify``: report.md, summary.json, runs.json, counterexamples.json (replayable
    with ``uasnn simulate --scenario``), config.json and progress.png (robustness against cost)."""
    from . import plots

    with result_folder(out) as tmp:
        plots.search_progress(tmp / "progress.png", result["runs"],
                              f"{label}, margin ≥ {result['margin']:g}: the smallest robustness reached")
        write_json(tmp / "summary.json", {k: v for k, v in result.items() if k != "runs"})
        write_json(tmp / "runs.json", result["runs"])
        # replayable: uasnn simulate --scenario counterexamples.json --index k
        write_json(tmp / "counterexamples.json", {
            "spec": result["spec"], "controller": label, "margin": result["margin"],
            "counterexamples": [{"method": method, **c} for method, runs in result["runs"].items() for r in runs
                                for c in r["counterexamples"]]})
        write_text_atomic(tmp / "report.md", with_provenance(render_report(result, label), metadata))
        write_json(tmp / "config.json", metadata)


def _bracket(r) -> str:
    if r["found"] is None:
        return f"none found above {r['none_found_above']:+.3f}"
    top = "—" if r["none_found_above"] is None else f"{r['none_found_above']:+.3f}"
    return f"{r['found']:+.4f} | {top}"


def render_frontier(result: dict) -> str:
    """report.md of ``uasnn frontier``: the bracket per flight and fault type, the probes, the paired
    comparison on the counterexamples."""
    fr = result["frontiers"]
    first = fr[0]
    budget = first.get("budget_forward_equivalents") or 0.0
    methods = list(first["probes"][0]["summary"])  # the methods every probe ran, in their order
    pool = result.get("pool", 1)
    lines = ["# The fault-tolerance frontier", "",
             f"Per flight and fault type (one fault, no second): bisection over the required budget margin in "
             f"[{result['low']:+g}, {result['high']:+g}], at most {result['probes']} probes, tolerance "
             f"{result['tolerance']:g}. A probe is the gradient method ({first['starts']} starts × "
             f"{first['iterations']} iterations, a gradient costing {result['cost_ratio']:.1f} forward rollouts) and "
             f"random search at its cost" + (f", starts and random-floor screened from {pool}× as many draws"
                                              if pool > 1 else "") +
             f": {budget:.0f} forward-equivalents × {first['seeds']} seed(s) per method.", "",
             "*found*: the largest budget margin of a verified counterexample (numpy LP margin, fault-free twin kept, "
             "verdict at dt/5); *none found above*: the lowest probed margin above it where no method found one, "
             "a search result, not a bound.", "",
             f"| flight | fault | found at margin | none found above | probes | counterexamples ({' / '.join(methods)}) |",
             "|---|---|---|---|---|---|"]
    for r in fr:
        by = [str(sum(1 for c in r["counterexamples"] if c["method"] == m)) for m in methods]
        cells = _bracket(r) if r["found"] is not None else f"— | {_bracket(r)}"
        lines.append(f"| {r['label']} | {r['fault_type']} | {cells} | {len(r['probes'])} | {' / '.join(by)} |")
    lines += ["", "## Probes", "", f"| flight | fault | margin probed | {' | '.join(methods)} | largest margin found |",
              "|---|---|---|" + "---|" * len(methods) + "---|"]
    for r in fr:
        for p in r["probes"]:
            s = p["summary"]
            found = "—" if p["largest_margin_found"] is None else f"{p['largest_margin_found']:+.4f}"
            counts = " | ".join(str(s[m]["counterexamples"]) for m in methods)
            lines.append(f"| {r['label']} | {r['fault_type']} | {p['margin']:+.4f} | {counts} | {found} |")
    cross = result["cross"]
    lines += ["", f"## The flights on the same counterexamples ({cross['n']} draws, every flight's)", ""]
    if cross["n"]:
        lines += ["| flight | kept |", "|---|---|"]
        lines += [f"| {k} | {sum(v)}/{len(v)} |" for k, v in cross["kept"].items()]
        lines += ["", "| pair | both kept | only the first | only the second | neither | McNemar p |",
                  "|---|---|---|---|---|---|"]
        lines += [f"| {k} | {p['both']} | {p['only_first']} | {p['only_second']} | {p['neither']} | "
                  f"{p['mcnemar_p']:.3g} |" for k, p in cross["pairs"].items()]
    else:
        lines.append("No counterexample was found, so there is nothing to compare.")
    return "\n".join(lines) + "\n"


def write_frontier(result: dict, out, metadata: dict):
    """results of ``uasnn frontier``: report.md, frontier.json, counterexamples.json (replayable with
    ``uasnn simulate --scenario``), config.json, frontier.png and one figure of each (flight, fault
    type)'s highest-margin counterexample's errors against the envelope."""
    from . import plots

    traces = result.get("traces", {})
    result = {k: v for k, v in result.items() if k != "traces"}
    with result_folder(out) as tmp:
        write_json(tmp / "frontier.json", result)
        plots.frontier(tmp / "frontier.png", result["frontiers"], "The fault-tolerance frontier")
        for (label, fault_type), tr in traces.items():
            plots.tracking_errors(tmp / f"counterexample_{label}_{fault_type}.png", tr["t"], tr["e"], tr["rho"],
                                  tr["lo"], tr["hi"], tr["alive"],
                                  f"{label}, {fault_type} fault: the highest-margin counterexample")
        write_json(tmp / "counterexamples.json", {
            "spec": result["spec"], "counterexamples": [
                {"controller": r["label"], "fault_type": r["fault_type"], **c}
                for r in result["frontiers"] for c in r["counterexamples"]]})
        write_text_atomic(tmp / "report.md", with_provenance(render_frontier(result), metadata))
        write_json(tmp / "config.json", metadata)
