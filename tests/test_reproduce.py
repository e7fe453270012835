"""`uasnn reproduce` on a short horizon: every output exists, verdicts agree with the metrics."""

import json

import pytest

from uasnn_jax.reproduce import FIGURE_NUMBERS, reproduce


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    reproduce(out=out, duration=2.0, save_every=10)
    return out


def recompute(key, metrics):
    """The verdict rules, written again from the claim texts (independent of claims.py)."""
    ran = [not (m["violated"] or m["singular"] or m["diverged"]) for m in metrics]
    if key == "envelope_kept":
        return all(r and m["max_envelope_ratio"] < 1 for r, m in zip(ran, metrics))
    if key == "steady_state_error":
        return all(r and max(m["final_abs_error"]) < 0.01 for r, m in zip(ran, metrics))
    if key == "settling_within_20s":
        return all(None not in m["settling_time"] and max(m["settling_time"]) <= 20 for m in metrics)
    if key == "no_overshoot":
        return all(r and all(m["no_sign_change"]) for r, m in zip(ran, metrics))
    if key == "observer_small":
        return all(m["observer_rms"] is not None and m["disturbance_rms"]
                   and m["observer_rms"] < 0.1 * m["disturbance_rms"] for m in metrics)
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
    """SPEC §2's figures: 553 N needed at 4 m/s, 170 N available (119 N with k₁ = 0.6)."""
    b = json.loads((short_run / "summary.json").read_text())["thrust_budget"]
    assert b["force_needed_at_peak"] == pytest.approx(553.4, abs=0.5)
    lim = {(l["u_max"], l["k_thruster1"]): l for l in b["limits"]}
    assert lim[(60.0, 0.0)]["max_surge_force"] == pytest.approx(4 * 60 / 2**0.5)
    assert lim[(60.0, 0.6)]["max_surge_force"] == pytest.approx(2**0.5 * (24 + 60))  # a1 = a2, a3 = a4
    assert lim[(60.0, 0.0)]["sustainable_speed"] == pytest.approx(1.9, abs=0.01)
