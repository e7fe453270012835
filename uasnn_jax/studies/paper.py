"""The paper's Section V as typed cases, one run and its claims (no files, no figures).

``run_paper(gains)`` rolls out every case in two compiled batches (the recorded grid and
comparison, and the metrics-only sweeps) and returns a ``PaperResult``: the cases, their
``Summary``, the traces of the recorded ones, the claims, the thrust budget, the literal
current's analysis and the sweeps. ``uasnn_jax.output.paper`` writes it.
"""

from __future__ import annotations

import dataclasses
import math
import time

import jax
import numpy as np

from ..analysis.budget import thrust_budget
from ..analysis.claims import Claim, aux_claim, comparison_claim, group_claims
from ..analysis.summary import Summary
from ..control.gains import Gains
from ..physics.current import FEASIBLE_AMPLITUDE, PAPER_AMPLITUDE, inertial_current
from ..physics.thrusters import U_MAX
from ..sim.rollout import simulate_batch
from ..sim.scan import Observation
from ..sim.scenario import PPC_U_MAX, Scenario, paper_scenario, stack_scenarios

TRAJECTORIES = ("straight", "spiral")
FAULTS = ("incipient", "intermittent", "abrupt")
ENVELOPES = ("table3", "tf20")
CURRENTS = (FEASIBLE_AMPLITUDE, PAPER_AMPLITUDE)
COMPARISON_CONTROLLERS = ("tsppc", "tsppc_no_aux", "ppc")
SWEEP_U_MAX = (10.0, 12.5, 15.0, 20.0, 25.0, 30.0, 40.0, 60.0, 85.0)
SATURATED_SHARE = 0.05  # "saturated for a real share of the run"
SWEEP_CONTROLLERS = ("tsppc", "tsppc_no_aux", "tsppc_variant", "ppc")
SWEEP_AMPLITUDES = tuple(float(a) for a in np.round(np.linspace(0.0, 2.0, 21), 3))
FIGURE_NUMBERS = {("straight", "incipient"): (4, 5), ("straight", "intermittent"): (6, 7),
                  ("straight", "abrupt"): (8, 9), ("spiral", "incipient"): (10, 11),
                  ("spiral", "intermittent"): (12, 13), ("spiral", "abrupt"): (14, 15)}
GROUPS = ("grid", "comparison", "umax", "current")


@dataclasses.dataclass(frozen=True)
class Case:
    """One paper experiment: the key of every result (hashable, ordered, named once)."""

    group: str  # "grid" (Figs 4–15), "comparison" (Figs 16–17), "umax" or "current" (sweeps)
    trajectory: str = "straight"
    fault: str = "abrupt"
    envelope: str = "table3"
    controller: str = "tsppc"
    current: float = FEASIBLE_AMPLITUDE  # A, m/s
    u_max: float = U_MAX  # N

    def __post_init__(self):
        if self.group not in GROUPS:
            raise ValueError(f"Case.group: unknown value {self.group!r}; choose one of {list(GROUPS)}")

    @property
    def name(self) -> str:
        a, u, c, tr = f"{self.current:g}", f"{self.u_max:g}", self.controller, self.trajectory
        return {"grid": f"{tr}_{self.fault}_{self.envelope}_A{a}", "comparison": f"cmp_{c}_{tr}_A{a}",
                "umax": f"umax_{c}_{u}", "current": f"current_{u}_A{a}"}[self.group]

    def scenario(self, duration, dt) -> Scenario:
        return paper_scenario(self.trajectory, self.fault, self.envelope, self.controller, u_max=self.u_max,
                              current_amplitude=self.current, duration=duration, dt=dt)


def grid(current=FEASIBLE_AMPLITUDE, envelope="table3", trajectories=TRAJECTORIES, faults=FAULTS):
    return tuple(Case("grid", tr, f, envelope, "tsppc", current, U_MAX) for tr in trajectories for f in faults)


def comparison(current=FEASIBLE_AMPLITUDE, trajectory="straight", controller="tsppc"):
    return Case("comparison", trajectory, "abrupt", "table3", controller, current, PPC_U_MAX)


def umax_case(controller, u_max):
    return Case("umax", "straight", "abrupt", "table3", controller, FEASIBLE_AMPLITUDE, u_max)


def current_case(u_max, amplitude):
    return Case("current", "straight", "abrupt", "table3", "tsppc", amplitude, u_max)


GRID_CASES = tuple(c for a in CURRENTS for env in ENVELOPES for c in grid(a, env))
COMPARISON_CASES = tuple(comparison(a, tr, c) for a in CURRENTS for tr in TRAJECTORIES for c in COMPARISON_CONTROLLERS)
UMAX_CASES = tuple(umax_case(c, u) for c in SWEEP_CONTROLLERS for u in SWEEP_U_MAX)
CURRENT_CASES = tuple(current_case(u, a) for u in (U_MAX, PPC_U_MAX) for a in SWEEP_AMPLITUDES)
RECORDED_CASES = GRID_CASES + COMPARISON_CASES  # recorded along time (figures)
SWEPT_CASES = UMAX_CASES + CURRENT_CASES  # metrics only


@dataclasses.dataclass(frozen=True)
class CaseRun:
    """Rollouts of a tuple of cases: their Summary (one row per case), the batched scenarios and,
    for recorded runs, the traces (numpy, batch first)."""

    cases: tuple
    summary: Summary
    scenarios: Scenario
    trace: Observation | None

    def index(self, case: Case) -> int:
        return self.cases.index(case)

    def summary_of(self, *cases) -> Summary:
        return self.summary[[self.index(c) for c in cases]]

    def trace_of(self, case: Case) -> Observation:
        i = self.index(case)
        return jax.tree_util.tree_map(lambda x: np.asarray(x[i]), self.trace)

    def scenario_of(self, case: Case) -> Scenario:
        i = self.index(case)
        return jax.tree_util.tree_map(lambda x: np.asarray(x[i]), self.scenarios)

    def split(self, n: int):
        """(the first ``n`` cases with their traces, the rest without): two runs flown as one batch."""
        part = lambda tree, rows: jax.tree_util.tree_map(lambda x: np.asarray(x)[rows], tree)
        head, tail = slice(None, n), slice(n, None)
        return (CaseRun(self.cases[head], self.summary[head], part(self.scenarios, head), part(self.trace, head)),
                CaseRun(self.cases[tail], self.summary[tail], part(self.scenarios, tail), None))


def run_cases(cases, gains: Gains, *, duration, dt, save_every=None) -> CaseRun:
    """One compiled batch over every case: recorded every ``save_every`` steps, or metrics only."""
    batch = stack_scenarios([c.scenario(duration, dt) for c in cases])
    if save_every is None:
        rollout = simulate_batch(batch, gains, metrics_only=True)
    else:
        rollout = simulate_batch(batch, gains, save_every=save_every)
    rollout = jax.device_get(rollout)
    return CaseRun(tuple(cases), Summary.of(rollout), batch, rollout.trace)


@dataclasses.dataclass(frozen=True)
class PaperResult:
    """Everything ``uasnn reproduce`` reports, before any file is written."""

    recorded: CaseRun
    swept: CaseRun
    claims: tuple  # Claim, for the main gain set
    other_claims: dict  # {gain-set label: tuple of Claim} for extra gain sets (grid and comparison)
    thrust_budget: dict
    literal_current: tuple  # one dict per literal-current grid case
    current_thresholds: dict  # {u_max: dict}
    saturating_u_max: float
    wall_time_s: float
    duration: float
    dt: float
    save_every: int

    def summary_of(self, *cases) -> Summary:
        run = self.recorded if cases[0] in self.recorded.cases else self.swept
        return run.summary_of(*cases)


def recorded_claims(run: CaseRun) -> list:
    """The per-case claims over each grid group, and TSPPC vs PPC (and with vs without (23)) per
    comparison setting."""
    claims = []
    for a in CURRENTS:
        for env in ENVELOPES:
            cases = grid(a, env)
            setting = f"TSPPC, 6 cases (2 trajectories × 3 faults), envelope {env}, A = {a:g} m/s, 60 N"
            claims += group_claims(run.summary_of(*cases), [c.name for c in cases], setting)
    for a in CURRENTS:
        for tr in TRAJECTORIES:
            tsppc, no_aux, ppc = (comparison(a, tr, c) for c in COMPARISON_CONTROLLERS)
            setting = f"{tr}, abrupt fault, {PPC_U_MAX:g} N, A = {a:g} m/s"
            claims.append(comparison_claim(run.summary_of(tsppc), run.summary_of(ppc), [tsppc.name, ppc.name], setting))
            claims.append(aux_claim(run.summary_of(tsppc), run.summary_of(no_aux), [tsppc.name, no_aux.name], setting))
    return claims


def saturating_u_max(swept: CaseRun) -> float:
    """The largest u_max of the sweep at which TSPPC saturates a real share of the run and keeps
    its envelope (the setting of the "under saturation" comparison)."""
    s = swept.summary_of(*(umax_case("tsppc", u) for u in SWEEP_U_MAX))
    ok = (np.nan_to_num(s.saturation_fraction) >= SATURATED_SHARE) & ~np.asarray(s.status.violated)
    return max(np.asarray(SWEEP_U_MAX)[ok]) if ok.any() else min(SWEEP_U_MAX)


def saturated_claims(swept: CaseRun, u_low: float) -> list:
    tsppc, no_aux, ppc = (umax_case(c, u_low) for c in ("tsppc", "tsppc_no_aux", "ppc"))
    share = float(swept.summary_of(tsppc).saturation_fraction[0])
    setting = (f"straight, abrupt fault, {u_low:g} N (TSPPC saturated {100 * share:.0f} % of steps), "
               f"A = {FEASIBLE_AMPLITUDE:g} m/s")
    return [comparison_claim(swept.summary_of(tsppc), swept.summary_of(ppc), [tsppc.name, ppc.name], setting),
            aux_claim(swept.summary_of(tsppc), swept.summary_of(no_aux), [tsppc.name, no_aux.name], setting)]


def literal_current_analysis(recorded: CaseRun, budget: dict, duration, dt):
    """Where and why the paper's literal current A = 2 m/s ends each grid case."""
    sc = paper_scenario("straight", "incipient", current_amplitude=PAPER_AMPLITUDE, duration=duration, dt=dt)
    lim = {(l["u_max"], l["k_thruster1"]): l for l in budget["limits"]}
    v_sust = lim[(U_MAX, 0.0)]["sustainable_speed"]
    # V_c = A (1 − cos ωt) first exceeds the sustainable speed at this time
    exceeds_at = math.acos(1.0 - v_sust / PAPER_AMPLITUDE) / float(sc.current.omega)
    rows = []
    for case in grid(PAPER_AMPLITUDE, "table3"):
        s = recorded.summary_of(case)
        row = s.row(0)
        t_end = row["t_end"]
        speed = float(inertial_current(sc.current, t_end)[0][0]) if math.isfinite(t_end) else float("nan")
        rows.append({"case": f"{case.trajectory}/{case.fault}", "t_end": t_end, "violated": row["violated"],
                     "axes_out": row["axes_out"], "current_speed_at_end": speed,
                     "saturation_fraction_before": row["saturation_fraction"]})
    return exceeds_at, tuple(rows)


def current_thresholds(swept: CaseRun, budget: dict) -> dict:
    lim = {(l["u_max"], l["k_thruster1"]): l for l in budget["limits"]}
    amps = np.asarray(SWEEP_AMPLITUDES)
    out = {}
    for u in (U_MAX, PPC_U_MAX):
        s = swept.summary_of(*(current_case(u, a) for a in SWEEP_AMPLITUDES))
        lost = ~s.success
        out[u] = {"largest_amplitude_kept": float(amps[~lost].max()) if (~lost).any() else float("nan"),
                  "smallest_amplitude_lost": float(amps[lost].min()) if lost.any() else float("nan"),
                  "budget_amplitude_no_fault": lim[(u, 0.0)]["sustainable_amplitude"],
                  "budget_amplitude_k1_0.6": lim[(u, 0.6)]["sustainable_amplitude"]}
    return out


def run_paper(gains: Gains, *, duration=100.0, dt=0.01, save_every=10, other_gains=None, progress=None) -> PaperResult:
    """Every experiment of Section V under ``gains``; ``other_gains`` ({label: Gains}) adds the
    grid and comparison claims of further gain sets (metrics only, the same cases)."""
    say = progress or (lambda *_: None)
    t0 = time.perf_counter()
    # one batch, one compiled program: the sweeps are recorded too (and the record dropped), which costs
    # less than compiling a second, metrics-only program for them
    recorded, swept = run_cases(RECORDED_CASES + SWEPT_CASES, gains, duration=duration, dt=dt,
                                save_every=save_every).split(len(RECORDED_CASES))
    say(f"{len(RECORDED_CASES)} recorded rollouts (paper grid and TSPPC-vs-PPC) and {len(SWEPT_CASES)} of the u_max "
        "and current sweeps, one batch")
    u_low = saturating_u_max(swept)
    claims = tuple(recorded_claims(recorded) + saturated_claims(swept, u_low))
    other = {}
    for label, g in (other_gains or {}).items():
        other[label] = tuple(recorded_claims(run_cases(RECORDED_CASES, g, duration=duration, dt=dt)))
        say(f"claims under the {label} gains")
    budget = thrust_budget(paper_scenario("straight", "incipient", current_amplitude=PAPER_AMPLITUDE,
                                          duration=duration, dt=dt))
    budget["literal_exceeds_budget_at"], literal = literal_current_analysis(recorded, budget, duration, dt)
    return PaperResult(recorded=recorded, swept=swept, claims=claims, other_claims=other, thrust_budget=budget,
                       literal_current=literal, current_thresholds=current_thresholds(swept, budget),
                       saturating_u_max=u_low, wall_time_s=time.perf_counter() - t0, duration=duration, dt=dt,
                       save_every=save_every)


__all__ = ["Case", "CaseRun", "PaperResult", "run_cases", "run_paper", "recorded_claims", "saturated_claims",
           "grid", "comparison", "umax_case", "current_case", "GRID_CASES", "COMPARISON_CASES", "UMAX_CASES",
           "CURRENT_CASES", "RECORDED_CASES", "SWEPT_CASES", "FIGURE_NUMBERS", "TRAJECTORIES", "FAULTS",
           "ENVELOPES", "CURRENTS", "SWEEP_U_MAX", "SWEEP_AMPLITUDES", "SWEEP_CONTROLLERS", "Claim"]
