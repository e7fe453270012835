"""``uasnn falsify``'s result folder: report.md, summary.json, runs.json and counterexamples.json (which
``uasnn simulate --scenario`` replays)."""

from __future__ import annotations

from .records import result_folder, with_provenance, write_json, write_text_atomic


def render_report(result: dict, label: str) -> str:
    s, budget = result["summary"], result["budget_forward_equivalents"]
    lines = [f"# Falsification of {label}: margin ≥ {result['margin']:g}", "",
             f"Per seed: the gradient method from {result['starts']} within-budget starts × {result['iterations']} "
             f"iterations, its gradient costing {result['cost_ratio']:.1f} forward rollouts (measured), "
             f"{budget:.0f} forward-equivalents in all; random search with as many sampler draws.", "",
             "| method | seeds falsified | median cost to the first | counterexamples | distinct |",
             "|---|---|---|---|---|"]
    for method, m in s.items():
        first = "—" if m["median_cost_to_first"] is None else f"{m['median_cost_to_first']:.0f}"
        lines.append(f"| {method} | {m['falsified']}/{m['seeds']} | {first} | {m['counterexamples']} | {m['distinct']} |")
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
    with result_folder(out) as tmp:
        write_json(tmp / "summary.json", {k: v for k, v in result.items() if k != "runs"})
        write_json(tmp / "runs.json", result["runs"])
        # replayable: uasnn simulate --scenario counterexamples.json --index k
        write_json(tmp / "counterexamples.json", {
            "spec": result["spec"], "controller": label, "margin": result["margin"],
            "counterexamples": [{"method": method, **c} for method, runs in result["runs"].items() for r in runs
                                for c in r["counterexamples"]]})
        write_text_atomic(tmp / "report.md", with_provenance(render_report(result, label), metadata))
        write_json(tmp / "config.json", metadata)
