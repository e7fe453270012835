"""Falsification's pieces: the search's parameterisation and its differentiable budget margin."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import uasnn_jax as u
from uasnn_jax.analysis import feasibility
from uasnn_jax.sim.sampling import draw_parameters, scenario_of_draw
from uasnn_jax.studies import falsify as F


def _draws(n=6, spec=u.SamplerSpec()):
    return spec, jax.device_get(draw_parameters(jax.random.PRNGKey(11), n, spec))


def test_the_starts_reproduce_their_draws_and_the_box_holds():
    """z of a start maps back to the draw it came from (to the clip of the logit); any z stays in the
    spec's ranges; a parameter its fault type does not use is recorded as the sampler records it."""
    spec, params = _draws()
    starts, z = F.starts_of(params, spec)
    back = jax.device_get(F.draws_of(z, starts, spec))
    for key in ("fault_onset", "fault_severity", "current_amplitude", "current_heading", "initial_error",
                "model_error_added_mass", "second_fault_onset"):
        np.testing.assert_allclose(back[key], params[key], rtol=2e-3, atol=2e-3 * np.ptp(params[key]) + 1e-9)
    for key in ("fault_type", "fault_thruster", "trajectory", "second_fault_type"):
        np.testing.assert_array_equal(back[key], params[key])
    wild = jax.tree_util.tree_map(lambda v: v + 40.0 * jnp.sign(jnp.sin(jnp.arange(v.size).reshape(v.shape) + 1.0)), z)
    out = jax.device_get(F.draws_of(wild, starts, spec))
    for key, (lo, hi) in F.search_box(spec).items():
        if key != "initial_fraction":
            inside = (out[key] >= lo - 1e-12) & (out[key] <= hi + 1e-12)
            used = np.asarray(starts.mask[key]) if key in starts.mask else np.ones(len(inside), bool)
            assert np.all(inside[used]), key
    unused = np.asarray(params["fault_type"]) != 1  # not incipient: the ramp is the sampler's record
    np.testing.assert_array_equal(out["fault_ramp"][unused], params["fault_ramp"][unused])


def test_the_differentiable_margin_is_the_lp_margin():
    spec, params = _draws(8)
    sc = jax.vmap(lambda p: scenario_of_draw(p, spec))({k: jnp.asarray(v) for k, v in params.items()})
    lp = feasibility(sc)["budget_margin"]
    n_grid = int(np.ceil(spec.duration / 1.0)) + 1
    jx = np.asarray(jax.jit(jax.vmap(lambda s: F.budget_margin(s, n_grid)))(sc))
    finite = np.isfinite(lp)
    np.testing.assert_allclose(jx[finite], lp[finite], rtol=1e-10, atol=1e-10)
    grad = jax.grad(lambda a: F.budget_margin(_with_amplitude(sc, a), n_grid))(jnp.asarray(0.4))
    assert np.isfinite(float(grad)) and float(grad) < 0  # a stronger current leaves less of the budget


def _with_amplitude(batch, a):
    one = jax.tree_util.tree_map(lambda x: x[0], batch)
    return u.replace(one, current=u.replace(one.current, amplitude=a))


@pytest.mark.slow
def test_every_method_charges_its_budget_and_verifies_what_it_reports():
    """On a short horizon with strong currents: each method spends at most its budget, and every
    counterexample it reports is lost after its fault's onset within the budget with its twin kept."""
    pytest.importorskip("cmaes")
    spec = u.SamplerSpec(duration=20.0, onset=(5.0, 15.0), current_amplitude=(0.3, 0.7))
    g = F.gradient_search(u.paper_gains(), spec, jax.random.PRNGKey(1), starts=8, iterations=2, log=lambda *_: None)
    assert g["cost_ratio"] > 1 and g["history"][-1]["cost"] == pytest.approx(16 * g["cost_ratio"])
    c = F.cmaes_search(u.paper_gains(), spec, jax.random.PRNGKey(2), budget=64, starts=4, population=8,
                       log=lambda *_: None)
    r = F.random_search(u.paper_gains(), spec, jax.random.PRNGKey(3), budget=64, log=lambda *_: None)
    for found in (g, c, r):
        for record in found["counterexamples"]:
            onset = F.first_onset({k: np.asarray([v]) for k, v in record["draw"].items()})[0]
            assert record["budget_margin"] >= 0 and record["t_end"] >= onset
            assert record["twin_max_ratio"] < 1
