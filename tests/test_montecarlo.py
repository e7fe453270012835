"""Monte Carlo: sampler ranges and reproducibility, chunking, sharding, the CLI."""

import json
import subprocess
import sys

import jax
import numpy as np
import pytest

import uasnn_jax as u
from helpers import GAINS, SHORT, assert_trees_close
from uasnn_jax import sim as mc
from uasnn_jax.sim.checks import check_step_size
from uasnn_jax.sim.rollout import _rollout_batch_jit as rollout_batch_jit
from uasnn_jax.analysis import Summary, mcnemar_exact, paired, wilson_interval

SAMPLER = mc.SamplerSpec(duration=SHORT)


@pytest.fixture(scope="module")
def sampled():
    return mc.sample_scenarios(jax.random.PRNGKey(3), 400, SAMPLER)


def test_sampler_respects_ranges(sampled):
    sc, p = sampled
    kind = np.asarray(p["fault_type"])
    faulty = kind != 0
    assert set(np.unique(kind)) == {0, 1, 2, 3}
    sev = np.asarray(p["fault_severity"])
    assert np.all(sev[~faulty] == 0) and np.all((sev[faulty] >= 0.1) & (sev[faulty] <= 1.0))
    onset = np.asarray(p["fault_onset"])
    assert onset.min() >= SAMPLER.onset[0] and onset.max() <= SAMPLER.onset[1]
    thr = np.asarray(p["fault_thruster"])
    assert thr.min() == 0 and thr.max() == 7
    second = np.asarray(p["second_fault_thruster"])
    has_second = second >= 0
    assert 0.15 < has_second.mean() < 0.35 and np.all(second[has_second] != thr[has_second])
    # an absent second fault acts on no thruster at all (no stray ripple): k = 0 beside the first fault
    k = np.asarray(jax.vmap(u.physics.fault_effectiveness, in_axes=(0, None))(sc.fault, 90.0))
    others = np.ones_like(k, dtype=bool)
    others[np.arange(len(thr)), thr] = False
    assert np.all(k[~has_second][others[~has_second]] == 0.0)
    A = np.asarray(p["current_amplitude"])
    assert A.min() >= SAMPLER.current_amplitude[0] and A.max() <= SAMPLER.current_amplitude[1]
    e0 = np.abs(np.asarray(p["initial_error"])) / 1.8  # ρ₀ of the table3 envelope
    assert e0.min() >= SAMPLER.initial_error[0] - 1e-12 and e0.max() <= SAMPLER.initial_error[1] + 1e-12
    assert np.abs(np.asarray(p["initial_error"])[:, 4]).max() <= 1.5
    for name in ("model_error_mass", "model_error_damping_linear", "model_error_added_mass"):
        d = np.asarray(p[name])
        assert d.min() >= -0.2 and d.max() <= 0.2 and d.std() > 0.05
    np.testing.assert_allclose(np.asarray(sc.truth.mass), 200.0 * (1 + np.asarray(p["model_error_mass"])))
    assert set(np.unique(np.asarray(p["trajectory"]))) == {0, 1}
    # every draw passes simulate_batch's validation (the checks it runs before compiling)
    mc.check_scenario(sc)
    mc.check_gains(GAINS, batch=400)
    check_step_size(sc, GAINS)


def test_sampler_is_reproducible_and_common_across_controllers(sampled):
    sc, p = sampled
    sc2, p2 = mc.sample_scenarios(jax.random.PRNGKey(3), 400, SAMPLER)
    sc_ppc, _ = mc.sample_scenarios(jax.random.PRNGKey(3), 400, SAMPLER, controller="ppc")
    for a, b in zip(jax.tree_util.tree_leaves(sc), jax.tree_util.tree_leaves(sc2)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(sc.eta0), np.asarray(sc_ppc.eta0))
    np.testing.assert_array_equal(np.asarray(sc.fault.severity), np.asarray(sc_ppc.fault.severity))
    assert float(sc_ppc.aux_enabled[0]) == 0.0 and float(sc_ppc.envelope.finite_time[0]) == 0.0
    other, _ = mc.sample_scenarios(jax.random.PRNGKey(4), 400, SAMPLER)
    assert not np.allclose(np.asarray(other.eta0), np.asarray(sc.eta0))


@pytest.mark.slow
def test_chunked_equals_simulate(sampled):
    """Each scenario of a chunked run equals simulate of it alone, whichever chunk it fell in (so
    any chunking gives the same numbers)."""
    sc, _ = sampled
    sub = mc.take(sc, 0, 6)
    chunked = Summary.of(mc.run_rollouts(sub, GAINS, chunk_size=3))  # 3 + 3: batch 3 is the tuning tests' shape too
    for j in range(6):
        single = Summary.of(u.simulate(jax.tree_util.tree_map(lambda x: x[j], sub), GAINS, metrics_only=True))
        assert_trees_close(chunked[j].metrics, single.metrics, rtol=1e-10)
    # one gain set per scenario: the runner cuts the gains into the same chunks as the scenarios
    sets = [u.make_gains(K1=0.5 + 0.1 * j, K2=0.8 + 0.2 * j) for j in range(6)]
    swept = Summary.of(mc.run_rollouts(sub, u.stack_gains(sets), chunk_size=4))  # 4 + 2 (padded)
    for j in (0, 5):
        own = Summary.of(u.simulate(jax.tree_util.tree_map(lambda x: x[j], sub), sets[j], metrics_only=True))
        assert_trees_close(swept[j].metrics, own.metrics, rtol=1e-10)


@pytest.mark.slow
def test_every_device_gives_the_same_bits(sampled):
    """The runner splits each chunk over the local devices (two here: conftest's configure_cpu): a
    scenario's numbers do not depend on which device ran it (bit for bit: every device runs the same
    program), and on how many there are only to round-off (a mesh of another size is another program,
    which XLA may fuse differently); one compiled program serves every chunk of a run."""
    assert len(jax.local_devices()) >= 2, jax.local_devices()
    sc, _ = sampled
    sub = mc.take(sc, 0, 8)
    before = rollout_batch_jit._cache_size()
    both = mc.run_rollouts(sub, GAINS, chunk_size=3)  # chunks of 3 per device: 6 + 2 (padded)
    assert rollout_batch_jit._cache_size() <= before + 1
    for device in jax.local_devices()[:2]:
        programs = rollout_batch_jit._cache_size()
        alone = mc.run_rollouts(sub, GAINS, chunk_size=3, devices=[device])  # 3 + 3 + 2 (padded)
        assert_trees_close(alone.metrics, both.metrics, rtol=1e-12, atol=1e-14)
        for x, y in zip(jax.tree_util.tree_leaves(both.status), jax.tree_util.tree_leaves(alone.status)):
            np.testing.assert_array_equal(x, y)
        if device == jax.local_devices()[0]:
            first = alone
        else:  # the same program on another device: the same bits
            for x, y in zip(jax.tree_util.tree_leaves(first), jax.tree_util.tree_leaves(alone)):
                np.testing.assert_array_equal(x, y)
        # one sharing pattern for the whole batch: one program for every chunk on these devices
        assert rollout_batch_jit._cache_size() <= programs + 1


@pytest.mark.slow
def test_simulate_batch_splits_the_batch_over_the_devices(sampled):
    """``simulate_batch`` runs an evenly splitting batch on every local device (``shard_map``) and
    gives the one-device numbers to round-off (each device's program is compiled on its own, so
    XLA may fuse it differently: not bit for bit); a batch that does not split runs on one device."""
    sc, _ = sampled
    sub = mc.take(sc, 0, 8)
    spread = u.simulate_batch(sub, GAINS, metrics_only=True, devices=jax.local_devices())  # a short batch: asked for
    alone = mc.run_rollouts(sub, GAINS, chunk_size=3, devices=jax.local_devices()[:1])  # the program compiled above
    assert len(spread.metrics.max_ratio.sharding.device_set) == 2
    assert_trees_close(spread.metrics, alone.metrics, rtol=1e-12)
    np.testing.assert_array_equal(spread.status.t_end, alone.status.t_end)
    assert mc.batch_mesh(7, 10_000) is None and mc.batch_mesh(8, 10_000).devices.size == 2
    assert mc.batch_mesh(8, sub.n_steps) is None  # below SPREAD_MIN_WORK by default: one device


def test_wilson_interval():
    lo, hi = wilson_interval(50, 100)
    assert lo == pytest.approx(0.4038, abs=1e-3) and hi == pytest.approx(0.5962, abs=1e-3)
    lo, hi = wilson_interval(100, 100)
    assert hi == 1.0 and lo == pytest.approx(0.963, abs=1e-3)


def test_exact_mcnemar_with_more_than_a_thousand_discordant_pairs():
    """Past 1023 discordant pairs 2ⁿ is beyond a float: p = 2·2⁻ⁿ for all on one side, 1 for a tie."""
    import math

    assert mcnemar_exact(0, 1030) == math.ldexp(1.0, -1029)
    assert mcnemar_exact(3600, 0) == 0.0 and mcnemar_exact(700, 700) == 1.0


def test_exact_mcnemar_against_the_binomial_tail():
    """p = 2 P(X ≤ min(b, c)), X ~ Bin(b + c, ½), written out from the binomial pmf."""
    from math import comb
    for b, c in ((4, 17), (0, 5), (10, 10), (1, 0)):
        n, k = b + c, min(b, c)
        tail = sum(comb(n, i) for i in range(k + 1)) * 0.5**n
        assert mcnemar_exact(b, c) == pytest.approx(min(1.0, 2 * tail), rel=1e-12)
    assert mcnemar_exact(4, 17) == pytest.approx(0.0072, abs=1e-4)  # the paired counts
    counts = paired(np.array([1, 1, 0, 0, 1], bool), np.array([1, 0, 1, 0, 0], bool))
    assert (counts["both"], counts["only_first"], counts["only_second"], counts["neither"]) == (1, 2, 1, 1)


def test_mcnemar_power_against_simulated_paired_trials():
    """With every discordant pair on one side, the exact test first rejects at 6 pairs (2·2⁻⁶ < 0.05 <
    2·2⁻⁵); at another share the power equals the rejection rate of simulated binomial counts."""
    from uasnn_jax.analysis import discordant_pairs_needed, mcnemar_power

    assert discordant_pairs_needed(1.0) == 6 and mcnemar_power(5, 1.0) == 0.0 and mcnemar_power(6, 1.0) == 1.0
    rng = np.random.default_rng(0)
    for n, share in ((30, 0.75), (72, 2 / 3)):
        wins = rng.binomial(n, share, size=20_000)
        rejected = np.mean([mcnemar_exact(int(k), n - int(k)) < 0.05 for k in wins])
        assert mcnemar_power(n, share) == pytest.approx(rejected, abs=0.015)
    n = discordant_pairs_needed(2 / 3)
    assert mcnemar_power(n, 2 / 3) >= 0.8 > max(mcnemar_power(m, 2 / 3) for m in range(1, n))
    with pytest.raises(ValueError, match="share"):
        discordant_pairs_needed(0.5)


def test_tiny_cli_run(tmp_path):
    from uasnn_jax.cli import main
    out = tmp_path / "mc"
    spec = tmp_path / "spec.toml"
    spec.write_text(f"duration = {SHORT}\ncurrent_amplitude = [0.0, 0.5]\n")
    assert main(["montecarlo", "--n", "6", "--chunk", "3", "--spec", str(spec), "--resolve", "2",
                 "--out", str(out)]) == 0
    for name in ("metrics.npz", "summary.json", "report.md", "spec.json", "config.json", "histograms.png",
                 "success_severity_onset.png", "success_margin.png", "success_current.png"):
        assert (out / name).exists(), name
    s = json.loads((out / "summary.json").read_text())
    assert set(s["flights"]) == {"tsppc", "ppc"} and s["flights"]["tsppc"]["n"] == 6
    for which in ("all_draws", "within_budget"):
        assert set(s["paired"]["tsppc vs ppc"][which]) == {"both", "only_first", "only_second", "neither", "mcnemar_p"}
    ts = s["flights"]["tsppc"]
    assert sum(ts["outcomes"].values()) == 6 and ts["verdict_check"]["rerun"] <= 2
    assert mc.SamplerSpec.from_dict(json.loads((out / "spec.json").read_text())) == mc.SamplerSpec.from_dict(
        {"duration": SHORT, "current_amplitude": [0.0, 0.5]})  # spec.json reloads as the spec it ran
    config = json.loads((out / "config.json").read_text())
    assert config["spec"]["current_amplitude"] == [0.0, 0.5] and config["spec"]["duration"] == SHORT
    data = np.load(out / "metrics.npz")
    assert data["tsppc/max_ratio"].shape == (6,) and data["param_fault_severity"].shape == (6,)
    assert data["budget_margin"].shape == (6,) and data["worst_k"].shape == (6, 8)
    assert set(np.unique(data["tsppc/fine_success"])) <= {-1, 0, 1}
    assert data["param_current_amplitude"].max() <= 0.5
    # no fault of these draws starts within the short horizon (onsets from 20 s): none is counted as tolerated
    faulty = int(np.sum(data["param_fault_type"] > 0))
    assert ts["faults_never_started"] == faulty > 0
    assert all(ts["within_budget"]["success_by_fault_type"][t]["n"] == 0 for t in u.physics.FAULT_TYPES[1:])
    assert "begin only after the horizon" in (out / "report.md").read_text()


def test_bad_sampler_spec_and_cli_values():
    with pytest.raises(ValueError, match="SamplerSpec.severity"):
        mc.SamplerSpec(severity=(0.5, 1.5))
    with pytest.raises(ValueError, match="SamplerSpec.onset"):
        mc.SamplerSpec(onset=(50.0, 10.0))
    with pytest.raises(ValueError, match=r"SamplerSpec.current_period: must be > 0"):
        mc.SamplerSpec(current_period=(0.0, 10.0))
    with pytest.raises(ValueError, match=r"SamplerSpec.model_error"):
        mc.SamplerSpec(model_error=1.5)
    with pytest.raises(ValueError, match=r"unknown SamplerSpec field\(s\) \['severty'\]"):
        mc.SamplerSpec.from_dict({"severty": [0.1, 0.2]})
    proc = subprocess.run([sys.executable, "-m", "uasnn_jax", "montecarlo", "--n", "-3"], capture_output=True,
                          text=True)
    assert proc.returncode == 2 and "positive integer" in proc.stderr and "Traceback" not in proc.stderr


def test_committed_spec_files_are_the_presets():
    """results/specs/*.json are the code's presets (one source of truth: the files are artefacts)."""
    from pathlib import Path

    from uasnn_jax.output.records import load_spec
    from uasnn_jax.sim.sampling import SPEC_PRESETS

    folder = Path(__file__).resolve().parents[1] / "results" / "specs"
    assert sorted(p.stem for p in folder.glob("*.json")) == sorted(SPEC_PRESETS)
    for name, spec in SPEC_PRESETS.items():
        assert load_spec(folder / f"{name}.json") == spec, name
    assert SPEC_PRESETS["fault_tolerance"] == mc.SamplerSpec()
