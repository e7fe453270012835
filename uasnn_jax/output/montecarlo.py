"""Writer of the Monte Carlo study: metrics.npz, summary.json, config.json and the figures."""

from __future__ import annotations


from ..analysis.budget import thrust_budget
from ..sim.scenario import paper_scenario
from ..studies.montecarlo import MonteCarloResult, study_statistics
from . import plots
from .records import result_folder, write_json, write_npz_atomic

HISTOGRAMS = {"max_ratio": "max |e|/ρ", "saturation_fraction": "share of steps saturated",
              "observer_relative": "observer RMS / disturbance RMS (t ≥ 20 s)", "stiffness": "stiffness dt·r·max gain"}


def budget_limits(spec):
    """The thrust budget's sustainable current amplitudes at the spec's u_max (intact, k₁ = 0.6)."""
    budget = thrust_budget(paper_scenario("straight", "none", current_amplitude=1.0, duration=2 * spec.dt,
                                          dt=spec.dt), u_max_values=(spec.u_max,))
    return {f"budget limit (A, {l['u_max']:g} N, k₁ = {l['k_thruster1']:g})": l["sustainable_amplitude"]
            for l in budget["limits"]}


def write_montecarlo(result: MonteCarloResult, out, config: dict, force=False):
    """The result folder, atomically. metrics.npz holds ``param_*`` (the draws) and
    ``<flight>_*`` (every column of the flight's Summary)."""
    stats = study_statistics(result)
    limits = budget_limits(result.spec)
    with result_folder(out, force) as tmp:
        arrays = {f"param_{k}": v for k, v in result.params.items()}
        for label, s in result.summaries.items():
            arrays.update({f"{label}_{k}": v for k, v in s.columns().items()})
        write_npz_atomic(tmp / "metrics.npz", **arrays)
        write_json(tmp / "summary.json", {**stats, "wall_time_s": result.wall_time_s, "budget_amplitude_limits": limits,
                                          "fault_type_codes": dict(enumerate(("none", "incipient", "intermittent",
                                                                              "abrupt")))})
        write_json(tmp / "config.json", config)
        ok = {label: s.success for label, s in result.summaries.items()}
        faulty = result.params["fault_type"] != 0
        plots.mc_histograms(tmp / "histograms.png",
                            {label: {k: s.columns()[k] for k in HISTOGRAMS} for label, s in result.summaries.items()},
                            HISTOGRAMS, f"Monte Carlo, n = {result.n} per flight")
        plots.mc_success_map(tmp / "success_severity_onset.png", result.params["fault_onset"][faulty],
                             result.params["fault_severity"][faulty], {c: v[faulty] for c, v in ok.items()},
                             "fault onset (s)", "fault severity k", "Success rate against fault severity × onset")
        plots.mc_success_curve(tmp / "success_current.png", result.params["current_amplitude"], ok,
                               "current amplitude A (m/s)", "Success rate against the current amplitude", limits)
    return stats
