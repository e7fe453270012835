"""Gain tuning: the parameterisation's guarantees, descent, resume, the gradient against central
differences and finite on every paper case, forward = reverse. Every test of the shared compiled
gradient program (``helpers.tiny_tuning``) is in this file, so that a parallel run (pytest-xdist,
one file per worker) compiles it once."""

import dataclasses
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import uasnn_jax as u
from helpers import GAINS, SHORT, short_scenario, tiny_tuning
from tuning import from_gains, to_gains, train
from tuning.objective import OBJECTIVES, ObjectiveWeights
from tuning.params import Margins, RawParams
from tuning.train import gradient_fn
from uasnn_jax.control.lyapunov import kappa1_static, kappa3
from uasnn_jax import sample_scenarios


@pytest.mark.parametrize("seed", range(20))
def test_parameterisation_guarantees_static_conditions(seed):
    keys = jax.random.split(jax.random.PRNGKey(seed), 6)
    scale = 10.0 ** jax.random.uniform(keys[0], (), minval=-1, maxval=1)
    raw = RawParams(*(scale * jax.random.normal(k, (6,)) for k in keys))
    m = Margins(kappa1_static=0.03, kappa3=0.05)
    g = to_gains(raw, m)
    for name in ("lam", "P", "K1", "K2", "K3"):
        assert np.all(np.asarray(getattr(g, name)) > 0)
    assert np.all(np.asarray(g.K4) >= 0)
    assert float(kappa3(g)) >= 0.05 - 1e-12
    assert float(kappa1_static(g)) >= 0.03 - 1e-12
    back = to_gains(from_gains(g, m), m)  # round trip
    for a, b in zip(jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(back)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-8)


def test_from_gains_refuses_gains_outside_the_margins():
    with pytest.raises(ValueError, match="static conditions"):
        from_gains(u.make_gains(K3=0.4))


def test_best_of_many_gain_family_keeps_the_centres_and_the_static_conditions():
    from tuning.best_of_many import gain_family

    tuned = u.make_gains(lam=0.2, K1=0.9, K2=1.5, K3=0.9)
    sets, labels = gain_family({"paper": GAINS, "tuned": tuned}, per_centre=7, scales=(0.5, 2.0))
    assert len(sets) == len(labels) == 2 + 2 * 7 and labels[:2] == ["paper", "tuned"]
    assert sum(lab.startswith("tuned ±2") for lab in labels) == 3  # 7 sets over 2 spreads: 4 + 3
    for a, b in zip(jax.tree_util.tree_leaves(sets[1]), jax.tree_util.tree_leaves(tuned)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    m = Margins()
    for g in sets[2:]:
        assert float(kappa3(g)) >= m.kappa3 - 1e-12 and float(kappa1_static(g)) >= m.kappa1_static - 1e-12
    spread = np.std([np.log(np.asarray(g.K1)) for g in sets[2:]])
    assert spread > 0.3  # the random sets do spread (log K₁ varies)


TINY, _ = tiny_tuning()  # the notebook 03 and the gradient checks run the same program


@pytest.mark.slow  # training iterations: ≈ 90 s on 2 cores; the gradient tests cover the objective by default
def test_objective_decreases_on_a_tiny_batch(tmp_path):
    _, history = train(TINY, tmp_path, log=lambda *_: None)
    losses = [h["loss"] for h in history]
    assert losses[-1] < losses[0], losses
    assert all(np.isfinite(losses))


@pytest.mark.slow
def test_checkpoint_resume_equals_uninterrupted(tmp_path):
    _, full = train(TINY, tmp_path / "a", log=lambda *_: None)
    train(TINY, tmp_path / "b", stop_after=2, log=lambda *_: None)
    _, resumed = train(TINY, tmp_path / "b", resume=True, log=lambda *_: None)
    assert len(resumed) == len(full)
    for a, b in zip(full, resumed):
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-10)


def test_barrier_is_measured_from_the_starting_ratio():
    """r₀ of the paper start is |e(0)|/ρ₀ = 1.5/1.8 on every axis (δ = 0: the bound on e's side is ρ);
    the barrier is 0 for a rollout that never exceeds r₀ and grows without bound towards 1."""
    from tuning.objective import envelope_excess, scenario_losses
    from uasnn_jax.sim import initial_envelope_ratio

    sc = u.paper_scenario("straight", "abrupt", current_amplitude=0.25, duration=SHORT)
    r0 = float(initial_envelope_ratio(sc))
    assert r0 == pytest.approx(1.5 / 1.8, rel=1e-12)
    sc2 = u.paper_scenario("spiral", "abrupt", current_amplitude=0.25, duration=SHORT,
                           initial_error=(-0.2, 0.9, 0.3, -0.1, 0.05, 0.4))
    assert float(initial_envelope_ratio(sc2)) == pytest.approx(0.9 / 1.8, rel=1e-12)
    excess = envelope_excess(jnp.array([0.5, r0, 0.9, 0.999]), r0)
    np.testing.assert_allclose(np.asarray(excess), [0.0, 0.0, (0.9 - r0) / (1 - r0), (0.999 - r0) / (1 - r0)],
                               rtol=1e-12)
    # the rollout's metrics from the shared compiled program (batch 3 on the short horizon)
    _, _, metrics = _objective_and_gradient(u.stack_scenarios([sc, sc, sc2]))
    reference = {"int_epsilon2": 1.0, "int_uc2": 1.0, "int_unsettled2": 1.0}
    at_start, _ = scenario_losses(metrics, reference, jnp.array([metrics.max_ratio[0], 0.0, 0.0]))
    assert float(at_start["barrier"][0]) == 0.0
    assert float(at_start["barrier"][1]) == pytest.approx(-np.log1p(-float(metrics.max_ratio[1])), rel=1e-12)



def test_band_barrier_sees_the_bound_at_zero():
    """On Table 3's one-sided band (0, 1), an error near z = 0 has |e|/ρ ≈ 0 but band ratio ≈ 1: the
    fault barrier reads it as safe, the band barrier as nearly lost; "band_tolerance" swaps the one for
    the other (closed forms −log(1 − y/(1 + 10⁻³))) and caps the saturation term."""
    from tuning.objective import scenario_losses

    sc = u.paper_scenario("straight", "abrupt", current_amplitude=0.25, duration=SHORT)
    _, _, metrics = _objective_and_gradient(u.stack_scenarios([sc, sc, sc]))
    y, q = jnp.array([0.02, 0.5, 0.9]), jnp.array([0.96, 0.0, 0.9])
    metrics = dataclasses.replace(metrics, max_ratio_after_onset=y, max_band_ratio_after_onset=q,
                                  int_du2=jnp.array([1e100, 1.0, 0.0]))
    reference = {"int_epsilon2": 1.0, "int_uc2": 1.0, "int_unsettled2": 1.0}
    start = jnp.zeros(3)
    terms, fault_total = scenario_losses(metrics, reference, start, OBJECTIVES["fault_tolerance"])
    band_terms, band_total = scenario_losses(metrics, reference, start, OBJECTIVES["band_tolerance"])
    closed = lambda r: -np.log1p(-np.asarray(r) / 1.001)
    np.testing.assert_allclose(np.asarray(terms["fault"]), closed([0.02, 0.5, 0.9]), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(terms["band"]), closed([0.96, 0.0, 0.9]), rtol=1e-12)
    # band_tolerance caps the saturation term at the barrier's ceiling log(1001): log1p(10¹⁰⁰) = 230 is not
    np.testing.assert_allclose(np.asarray(terms["saturation"]), np.log1p([1e100, 1.0, 0.0]), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(band_terms["saturation"]), [np.log(1001.0), np.log(2.0), 0.0], rtol=1e-12)
    saturation = 0.1 * (np.asarray(band_terms["saturation"]) - np.asarray(terms["saturation"]))
    np.testing.assert_allclose(np.asarray(band_total - fault_total),
                               closed([0.96, 0.0, 0.9]) - closed([0.02, 0.5, 0.9]) + saturation, rtol=1e-9, atol=1e-12)
    assert float(terms["band"][0]) > 3.0 > 0.03 > float(terms["fault"][0])

# --- gradients of the objective through the rollout (the shared tiny program) ---
def _objective_and_gradient(scenarios):
    """Value and gradient of the tuning objective (raw gain parameters) through the batched
    rollout with remat: the compiled program the tuning tests use (batch 3, the short horizon)."""
    _, grad = tiny_tuning()
    (value, (_, _, metrics)), g = grad(from_gains(GAINS), scenarios, {"int_epsilon2": 10.0, "int_uc2": 3e4, "int_unsettled2": 1.0})
    return value, g, metrics


def test_gradient_matches_central_differences():
    """Reverse mode through the scan (with remat) against central differences of the same objective,
    along a random direction and along one coordinate."""
    sc = u.stack_scenarios([short_scenario("straight", "incipient"), short_scenario("spiral", "abrupt"),
                            short_scenario("straight", "intermittent", current_amplitude=0.5)])
    _, grad = tiny_tuning()
    # off the paper's symmetric point: its per-axis gains are equal, where max(P), max(K₄) of the
    # parameterisation have a kink (six-way ties) and a one-sided difference is not the gradient
    asymmetry = jax.random.split(jax.random.PRNGKey(1), 6)
    raw = jax.tree_util.tree_map(lambda x, k: x + 0.2 * jax.random.normal(k, x.shape, x.dtype), from_gains(GAINS),
                                 type(from_gains(GAINS))(*asymmetry))
    reference = {"int_epsilon2": 10.0, "int_uc2": 3e4, "int_unsettled2": 1.0}
    value_at = lambda r: float(grad(r, sc, reference)[0][0])
    g = grad(raw, sc, reference)[1]
    leaves = jax.tree_util.tree_leaves(g)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in leaves)
    key = jax.random.PRNGKey(0)
    direction = jax.tree_util.tree_map(lambda x: jax.random.uniform(key, x.shape, x.dtype, -1, 1), raw)
    analytic = sum(float(jnp.vdot(a, d)) for a, d in zip(leaves, jax.tree_util.tree_leaves(direction)))
    h = 1e-6
    shift = lambda sgn, d: jax.tree_util.tree_map(lambda x, dx: x + sgn * h * dx, raw, d)
    numeric = (value_at(shift(1, direction)) - value_at(shift(-1, direction))) / (2 * h)
    assert abs(analytic - numeric) / abs(numeric) < 1e-4, (analytic, numeric)
    e = jax.tree_util.tree_map(jnp.zeros_like, raw)
    e = u.replace(e, K2=e.K2.at[0].set(1.0))  # one coordinate: the raw K₂ of axis x
    numeric = (value_at(shift(1, e)) - value_at(shift(-1, e))) / (2 * h)
    assert abs(float(g.K2[0]) - numeric) / max(abs(numeric), 1e-8) < 1e-4, (float(g.K2[0]), numeric)


def test_no_nan_in_values_or_gradients_for_every_paper_case():
    """All trajectories × faults × both currents, TSPPC and PPC, through the batched rollout and its
    gradient: finite everywhere, also where the literal current ends the rollout (the held branch
    is what the gradient sees). Three cases per call of the shared compiled program."""
    cases = [short_scenario(tr, f, current_amplitude=a, controller=c, u_max=85.0 if c == "ppc" else 60.0)
             for tr in ("straight", "spiral") for f in ("none", "incipient", "intermittent", "abrupt")
             for a in (0.25, 2.0) for c in ("tsppc", "ppc")]
    cases.append(cases[-1])  # 33 = 11 batches of 3
    violated = 0
    for i in range(0, len(cases), 3):
        value, g, metrics = _objective_and_gradient(u.stack_scenarios(cases[i:i + 3]))
        assert np.isfinite(float(value)), i
        for leaf in jax.tree_util.tree_leaves(g) + jax.tree_util.tree_leaves(metrics):
            assert not np.isnan(np.asarray(leaf, float)).any(), i
        literal = np.asarray([float(sc.current.amplitude) == 2.0 for sc in cases[i:i + 3]])
        violated += int(np.sum(literal & (np.asarray(metrics.t_last) < SHORT - 1.0)))
    assert violated >= 8, violated  # the 60 N literal-current cases end early (docs/model.md §2): their gradients were checked


@pytest.mark.slow  # forward mode compiles its own (36-direction) program: ≈ 40 s on 2 cores
def test_forward_and_reverse_gradients_agree():
    scenarios, _ = sample_scenarios(jax.random.PRNGKey(5), TINY.batch, TINY.spec())
    reference = {"int_epsilon2": 1.0, "int_uc2": 1e4, "int_unsettled2": 1.0}
    raw = from_gains(u.paper_gains())
    rev = gradient_fn(TINY, ObjectiveWeights(), Margins())(raw, scenarios, reference)
    fwd = gradient_fn(dataclasses.replace(TINY, mode="forward"), ObjectiveWeights(), Margins())(raw, scenarios,
                                                                                                  reference)
    assert float(rev[0][0]) == pytest.approx(float(fwd[0][0]), rel=1e-12)
    for a, b in zip(jax.tree_util.tree_leaves(rev[1]), jax.tree_util.tree_leaves(fwd[1])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-7, atol=1e-12)
    assert any(float(jnp.max(jnp.abs(x))) > 0 for x in jax.tree_util.tree_leaves(rev[1]))


@pytest.mark.slow  # ≈ 1 min; keeps the default run well under 10 min on 2 cores
def test_tune_cli_writes_every_output(tmp_path):
    import json

    from uasnn_jax.cli import main
    out = tmp_path / "tuning"
    assert main(["tune", "--iterations", "1", "--batch", "2", "--heldout", "2", "--duration", "1",
                 "--out", str(out)]) == 0
    for name in ("tuned_gains.json", "es_gains.json", "history.csv", "es_history.csv", "loss_curve.png",
                 "before_after.png", "budget.png", "comparison.md", "comparison.json", "config.json",
                 "checkpoint.npz", "heldout_metrics.npz"):
        assert (out / name).exists(), name
    result = json.loads((out / "comparison.json").read_text())
    assert set(result["heldout"]["flights"]) == {"paper", "tuned", "es_baseline"} and len(result["acceptance"]) == 5
    assert result["heldout"]["n"] == 2 and result["heldout"]["within_budget_only"]
    assert set(result["heldout"]["montecarlo"]["paired"]) == {"paper vs tuned", "paper vs es_baseline",
                                                              "tuned vs es_baseline"}


@pytest.mark.slow  # ≈ 1 min: a second tiny tune run
def test_tune_envelope_writes_the_envelope_and_resumes_into_the_evaluation(tmp_path):
    """--tune-envelope: the settling objective by default, the tuned envelope in tuned_gains.json
    (loadable), and a --resume at the last iteration reruns the evaluation only."""
    import json

    from uasnn_jax.cli import main
    from uasnn_jax.output import load_gains
    out = tmp_path / "tuning"
    args = ["tune", "--tune-envelope", "--iterations", "1", "--batch", "2", "--heldout", "2", "--duration", "1",
            "--no-baseline", "--out", str(out)]
    assert main(args) == 0
    config = json.loads((out / "config.json").read_text())
    assert config["config"]["objective"] == "settling" and config["config"]["tune_envelope"]
    _, record = load_gains(out / "tuned_gains.json")
    assert set(record["envelope"]) == {"k", "tf"} and len(record["envelope"]["tf"]) == 6
    assert all(t > 0 for t in record["envelope"]["tf"])
    (out / "comparison.md").unlink()
    assert main(args + ["--resume"]) == 0
    assert (out / "comparison.md").exists()


@pytest.mark.slow  # ≈ 1 min: the gradient of a batch split over the two devices compiles its own program
def test_training_compiles_the_split_gradient_once(tmp_path, monkeypatch):
    """With the batch split over the devices (``SPREAD_MIN_WORK`` lowered so the tiny batch of 4 is
    split), the gradient comes back replicated on both devices; the loop feeds the updated
    parameters back from the host, so every iteration after the first reuses its program."""
    from uasnn_jax.sim import batch

    monkeypatch.setattr(batch, "SPREAD_MIN_WORK", 0)
    cfg = dataclasses.replace(TINY, batch=4, iterations=3)
    fn = gradient_fn(cfg, OBJECTIVES[cfg.objective], Margins())  # the program train() runs
    before = fn._cache_size()
    _, history = train(cfg, tmp_path, log=lambda *_: None)
    assert len(history) == 3 and fn._cache_size() == before + 1
    # the split gradient equals the one-device gradient to round-off (a fresh program, traced unsplit)
    scenarios, _ = sample_scenarios(jax.random.PRNGKey(5), cfg.batch, cfg.spec())
    reference = {"int_epsilon2": 1.0, "int_uc2": 1e4, "int_unsettled2": 1.0}
    raw = from_gains(u.paper_gains())
    split = fn(raw, scenarios, reference)
    monkeypatch.setattr(batch, "SPREAD_MIN_WORK", 10**15)
    sys.modules["tuning.train"]._gradient_fn.cache_clear()
    one = gradient_fn(cfg, OBJECTIVES[cfg.objective], Margins())(raw, scenarios, reference)
    assert float(split[0][0]) == pytest.approx(float(one[0][0]), rel=1e-12)
    for a, b in zip(jax.tree_util.tree_leaves(split[1]), jax.tree_util.tree_leaves(one[1])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=1e-14)


def test_the_directional_check_against_a_quadratic():
    """``tuning.directional.directional`` on L(θ) = ½‖θ‖² (gradient θ): the predicted L at θ − hθ/‖θ‖ is
    ½‖θ‖² − h‖θ‖, the actual ½(‖θ‖ − h)², and ‖g‖ = ‖θ‖ = 5 for θ = (3, 4)."""
    from tuning.directional import directional

    def grad(theta, scenarios, reference):
        value = 0.5 * sum(float(jnp.sum(x ** 2)) for x in jax.tree_util.tree_leaves(theta))
        return (value, (None, jnp.array([value]), None)), theta

    r = directional(grad, {"a": jnp.array([3.0]), "b": jnp.array([4.0])}, None, None, steps=(0.5, 2.0))
    assert r["value"] == pytest.approx(12.5) and r["gradient_norm"] == pytest.approx(5.0)
    for row in r["steps"]:
        assert row["predicted"] == pytest.approx(12.5 - 5.0 * row["h"])
        assert row["actual"] == pytest.approx(0.5 * (5.0 - row["h"]) ** 2)


def test_the_es_direction_points_up_a_linear_score():
    """``tuning.es.es_direction`` on score(x) = a·x: each antithetic pair ±ε ranks the side with a·ε > 0
    higher, so ĝ·a = Σ |Δrank| |a·ε| > 0 whatever the draw; the scores are a·(x ± σε)."""
    from tuning.es import es_direction

    a, flat = jnp.array([1.0, -2.0, 0.5, 3.0]), jnp.array([0.1, 0.2, 0.3, 0.4])
    for seed in range(5):
        g, scores = es_direction(lambda x: float(a @ x), flat, jax.random.PRNGKey(seed), 8, 0.1)
        assert float(g @ a) > 0
        half = jax.random.normal(jax.random.PRNGKey(seed), (4, 4), flat.dtype)
        eps = jnp.concatenate([half, -half])
        np.testing.assert_allclose(scores, np.asarray((flat + 0.1 * eps) @ a), rtol=1e-12)
