"""`uasnn reproduce` on a short horizon: every output exists, verdicts agree with the metrics."""

import json

import pytest

from uasnn_jax.cli import main
from uasnn_jax.studies.paper import FIGURE_NUMBERS


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper") / "out"
    assert main(["reproduce", "--duration", "2", "--save-every", "10", "--out", str(out)]) == 0
    return out


def recompute(key, metrics):
    """The verdict rules, written again from the claim texts (independent of claims.py)."""
    ran = [not (m["violated"] or m["singular"] or m["diverged"]) for m in metrics]
    if key == "envelope_kept":
        return all(r and m["max_ratio"] < 1 for r, m in zip(ran, metrics))
    if key == "steady_state_error":
        return all(r and max(m["final_abs_error"]) < 0.01 for r, m in zip(ran, metrics))
    if key == "settling_within_20s":  # a settled axis has a last time above 0.01 before the end
        return all(r and all(t < m["t_last"] for t in m["last_unsettled"]) and max(m["last_unsettled"]) <= 20
                   for r, m in zip(ran, metrics))
    if key == "no_overshoot":
        return all(r and all(m["no_sign_change"]) for r, m in zip(ran, metrics))
    if key == "observer_small":
        return all(m["observer_n"] > 0 and sum(m["observer_sq"]) < 0.01 * sum(m["disturbance_sq"]) for m in metrics)
    a, b = metrics
    if key == "tsppc_beats_ppc":
        return (not a["violated"]) and (not b["violated"]) and a["int_e2"] < b["int_e2"]
    if key == "aux_contributes":
        return abs(a["int_e2"] - b["int_e2"]) > 0.01 * b["int_e2"]
    raise KeyError(key)


def test_every_output_exists(short_run):
    out = short_run
    assert (out / "summary.md").stat().st_size > 1000
    config = json.loads((out / "config.json").read_text())
    assert config["versions"]["jax"] and config["git_revision"]
    figs = {p.name for p in (out / "figures").glob("*.png")}
    for (tr, f), (a, b) in FIGURE_NUMBERS.items():
        assert f"fig{a:02d}_tracking_{tr}_{f}.png" in figs and f"fig{b:02d}_observer_{tr}_{f}.png" in figs
    for name in ("fig16_tsppc_vs_ppc_surge.png", "fig17_tsppc_vs_ppc_yaw.png", "thrusters_straight_abrupt.png",
                 "fault_profiles.png", "path3d_straight.png", "path3d_spiral.png", "current_sweep.png",
                 "umax_sweep.png", "literal_current_straight.png"):
        assert name in figs
    for p in (out / "figures").glob("*.png"):
        assert p.stat().st_size > 10_000


def test_claims_agree_with_the_metrics(short_run):
    summary = json.loads((short_run / "summary.json").read_text())
    metrics = {c["name"]: c["metrics"] for c in summary["cases"]}
    assert len(summary["claims"]) >= 25
    for claim in summary["claims"]:
        expected = recompute(claim["key"], [metrics[n] for n in claim["case_names"]])
        assert claim["holds"] == expected, claim
    md = (short_run / "summary.md").read_text()
    assert md.count("**holds**") + md.count("**fails**") == len(summary["claims"])


def test_thrust_budget_numbers(short_run):
    """docs/model.md §2's figures: 553 N needed at 4 m/s, 170 N available (119 N with k₁ = 0.6)."""
    b = json.loads((short_run / "summary.json").read_text())["thrust_budget"]
    assert b["force_needed_at_peak"] == pytest.approx(553.4, abs=0.5)
    lim = {(l["u_max"], l["k_thruster1"]): l for l in b["limits"]}
    assert lim[(60.0, 0.0)]["max_surge_force"] == pytest.approx(4 * 60 / 2**0.5)
    assert lim[(60.0, 0.6)]["max_surge_force"] == pytest.approx(2**0.5 * (24 + 60))  # a1 = a2, a3 = a4
    assert lim[(60.0, 0.0)]["sustainable_speed"] == pytest.approx(1.9, abs=0.01)


def _synthetic_summary(max_ratio, violated, last_unsettled, final, observer_sq, disturbance_sq):
    """A Summary of hand-set numbers (no simulation): three cases, t_last = 99.99 s."""
    import numpy as np

    from uasnn_jax import Summary
    from uasnn_jax.control.controller import TSPPCMetrics
    from uasnn_jax.sim import Metrics, Status

    n = len(max_ratio)
    vec = lambda v: np.broadcast_to(np.asarray(v, float), (n, 6)).copy()
    metrics = Metrics(
        n_valid=np.full(n, 10000.0), t_last=np.full(n, 99.99), max_ratio=np.asarray(max_ratio, float),
        max_ratio_after_onset=np.asarray(max_ratio, float), max_band_ratio_after_onset=np.asarray(max_ratio, float),
        soft_max_band_ratio_after_onset=np.asarray(max_ratio, float),
        min_signed_ratio=vec([[0.1]]), last_unsettled=vec(last_unsettled), int_unsettled2=np.zeros(n), final_abs_error=vec(final),
        saturated_steps=np.zeros(n), disturbance_sq=vec(disturbance_sq),
        observer_n=np.full(n, 8000.0), stiffness=np.full(n, 1.4), stiff_since=np.full(n, np.inf),
        ratio_when_stiff=np.zeros(n), substepped_steps=np.zeros(n),
        int_epsilon2=np.ones(n), int_e2=np.ones(n), int_uc2=np.ones(n), int_du2=np.zeros(n),
        law=TSPPCMetrics(observer_sq=vec(observer_sq), kappa1_min=np.full(n, 0.05), kappa2_min=np.full(n, 0.5),
                         kappa3=np.full(n, 0.095), za_norm_max=np.full(n, 0.002)))
    violated = np.asarray(violated, bool)
    status = Status(alive=~violated, invalid=np.zeros(n, bool), violated=violated, singular=np.zeros(n, bool), diverged=np.zeros(n, bool),
                    t_end=np.where(violated, 50.0, np.inf), axis_out=np.zeros((n, 6), bool))
    return Summary(metrics, status, np.full(n, 0.01))


def test_group_claims_from_hand_set_numbers():
    """The claims are decided from a Summary alone: hand-set numbers give known verdicts."""
    from uasnn_jax.analysis import group_claims

    ok = _synthetic_summary([0.8, 0.9, 0.7], [False] * 3, [[54.0], [19.0], [12.0]], [[0.005]] * 3,
                            [[1.0]] * 3, [[400.0]] * 3)
    claims = {c.key: c for c in group_claims(ok, ["a", "b", "c"], "synthetic")}
    assert claims["envelope_kept"].holds and claims["envelope_kept"].deciding_value == 0.9
    assert claims["steady_state_error"].holds
    assert not claims["settling_within_20s"].holds and claims["settling_within_20s"].deciding_value == 54.0
    assert claims["settling_within_20s"].cases_holding == 2
    assert claims["observer_small"].holds and claims["observer_small"].deciding_value == 0.05  # √(1/400)
    lost = _synthetic_summary([0.8, 0.95, 0.7], [False, True, False], [[10.0]] * 3, [[0.005], [0.3], [0.005]],
                              [[1.0]] * 3, [[400.0]] * 3)
    claims = {c.key: c for c in group_claims(lost, ["a", "b", "c"], "synthetic")}
    assert not claims["envelope_kept"].holds and claims["envelope_kept"].cases_holding == 2
    assert not claims["steady_state_error"].holds and not claims["no_overshoot"].holds
    import math
    assert math.isnan(claims["settling_within_20s"].deciding_value)  # an ended rollout never settled
