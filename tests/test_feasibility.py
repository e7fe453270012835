"""The thrust budget LP, the tracking demand, the feasibility margin and the Monte Carlo outcome
taxonomy, each against something independent of the code under test."""

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import uasnn_jax as u
from uasnn_jax.analysis.budget import effective_allocation
from uasnn_jax.analysis import (difference_interval, feasibility, max_surge_force, minimax_thrust, tracking_demand,
                                worst_effectiveness_loss)
from uasnn_jax.physics.kinematics import attitude
from uasnn_jax.physics.current import body_frame_current, inertial_current
from uasnn_jax.physics.thrusters import thruster_matrix
from uasnn_jax.physics.vehicle import acceleration
from uasnn_jax.sim import SPEC_PRESETS
from uasnn_jax.studies.montecarlo import TAXONOMY, outcome, stratified_sample

from helpers import short_scenario


def _one_dimensional_minimax(B, tau):
    """min_z max_i |w0_i + z v_i| over the 1-D null space of a 6 × 7 B: a convex piecewise-linear
    function of one variable, minimised at a breakpoint (independent of the vertex enumeration)."""
    w0 = np.linalg.lstsq(B, tau, rcond=None)[0]
    v = np.linalg.svd(B)[2][-1]
    # breakpoints: w0_i + z v_i = ±(w0_j + z v_j)
    zs = [(-w0[i] - s * w0[j]) / (v[i] + s * v[j]) for i in range(7) for j in range(7) for s in (1, -1)
          if abs(v[i] + s * v[j]) > 1e-12]
    return min(np.max(np.abs(w0 + z * v)) for z in zs)


def test_minimax_thrust_equals_a_one_dimensional_search():
    rng = np.random.default_rng(3)
    B = rng.normal(size=(20, 6, 7))
    tau = rng.normal(size=(20, 4, 6))
    t, w = minimax_thrust(B, tau)
    for b in range(20):
        for j in range(4):
            assert t[b, j] == pytest.approx(_one_dimensional_minimax(B[b], tau[b, j]), rel=1e-9)
    np.testing.assert_allclose(np.einsum("bij,btj->bti", B, w), tau, atol=1e-10)  # w delivers τ
    np.testing.assert_allclose(np.max(np.abs(w), axis=-1), t, rtol=1e-12)  # at the share t


def test_lost_thrusters_keep_what_the_others_deliver():
    """Vertical thrusters 5 and 8 (a diagonal pair) at total loss: surge is still 4 × 60/√2 N; the
    other diagonal pair, 6 and 7, gives heave without roll or pitch, but no roll moment."""
    k = np.array([0, 0, 0, 0, 1.0, 0, 0, 1.0])
    B = effective_allocation(np.asarray(thruster_matrix(), float), 60.0, k)
    t, w = minimax_thrust(B, np.array([[10.0, 0, 0, 0, 0, 0], [0, 0, 10.0, 0, 0, 0], [0, 0, 10.0, 3.0, 0, 0]]))
    assert t[0] == pytest.approx(10.0 / (4 * 60 / 2**0.5), rel=1e-9)
    assert t[1] == pytest.approx(5.0 / 60.0, rel=1e-6)  # 5 N on each of thrusters 6 and 7
    assert t[2] > 1e6  # a roll moment as well: only the lost thrusters could give it


def test_max_surge_force_closed_forms():
    B0 = thruster_matrix()
    assert max_surge_force(B0, 60.0)[0] == pytest.approx(4 * 60 / 2**0.5, rel=1e-12)
    # thruster 1 at k = 0.6: thrusters 1 and 2 balance sway and yaw at 24 N each; 3, 4 at 60 N
    assert max_surge_force(B0, 60.0, np.array([0.6] + [0.0] * 7))[0] == pytest.approx(2**0.5 * (24 + 60), rel=1e-12)


def test_tracking_demand_flies_the_desired_trajectory_open_loop():
    """Feeding τ_d(t) to the truth model (current, 20 % model error) from η_d(0), ν_d(0) makes it
    follow η_d: integrated by RK4 at 0.01 s, the pose stays on η_d to the integrator's accuracy."""
    sc = short_scenario("spiral", "none", current_amplitude=0.4)
    sc = u.sim.scenario.Scenario(**{**sc.__dict__, "current": type(sc.current)(
        sc.current.amplitude, sc.current.omega, sc.current.phase, jnp.asarray(0.7))})
    dt, steps = 0.01, 1000

    def rhs(t, x):
        eta, nu = x
        att = attitude(eta)
        nu_c, nu_c_dot = body_frame_current(*inertial_current(sc.current, t), att, nu)
        return att.J_apply(nu), acceleration(sc.truth, att, nu, tracking_demand(sc, t), nu_c, nu_c_dot)

    def step(x, k):
        t = k * dt
        k1 = rhs(t, x)
        k2 = rhs(t + dt / 2, jax.tree_util.tree_map(lambda a, b: a + dt / 2 * b, x, k1))
        k3 = rhs(t + dt / 2, jax.tree_util.tree_map(lambda a, b: a + dt / 2 * b, x, k2))
        k4 = rhs(t + dt, jax.tree_util.tree_map(lambda a, b: a + dt * b, x, k3))
        return jax.tree_util.tree_map(lambda a, b1, b2, b3, b4: a + dt / 6 * (b1 + 2 * b2 + 2 * b3 + b4),
                                      x, k1, k2, k3, k4), None

    eta_d0, eta_d_dot0, _ = u.control.trajectory.desired(sc.trajectory, jnp.asarray(0.0))
    x0 = (eta_d0, attitude(eta_d0).J_inv_apply(eta_d_dot0))
    (eta, _), _ = jax.lax.scan(step, x0, jnp.arange(steps))
    eta_d, _, _ = u.control.trajectory.desired(sc.trajectory, jnp.asarray(steps * dt))
    assert np.max(np.abs(eta - eta_d)) < 1e-8
    assert np.linalg.norm(tracking_demand(sc, jnp.asarray(5.0))[:2]) > 10.0  # not a trivial check: the current costs thrust


def test_worst_effectiveness_loss_of_the_paper_faults():
    for fault, k in (("none", 0.0), ("incipient", 0.6), ("intermittent", 0.6), ("abrupt", 0.6)):
        worst = np.asarray(worst_effectiveness_loss(short_scenario(fault=fault, duration=100.0, faulty_thruster=2)))
        assert worst[2] == pytest.approx(k, abs=1e-3)
        assert np.all(np.delete(worst, 2) == 0.0)


def test_feasibility_margin_falls_with_current_and_fault():
    def margin(amplitude, fault):
        sc = u.stack_scenarios([short_scenario("straight", fault, duration=100.0, current_amplitude=amplitude)])
        return feasibility(sc)["budget_margin"][0]

    calm, strong = margin(0.1, "none"), margin(0.45, "none")
    assert 0 < strong < calm < 1
    assert margin(0.45, "abrupt") < strong  # thruster 1 at k = 0.6
    assert margin(1.2, "none") < 0  # beyond the 0.95 m/s budget of docs/model.md §2


def test_outcome_taxonomy_and_stratified_sample():
    ok = np.array([1, 0, 0, 0, 0, 1], bool)
    s = types.SimpleNamespace(success=ok, status=types.SimpleNamespace(t_end=np.array([np.inf, 3, 30, 60, 60, np.inf])))
    margin = np.array([0.5, 0.5, 0.5, 0.5, -0.1, 0.5])
    onset = np.array([20, 20, 20, 80, 20, 20.0])
    unresolved = np.array([0, 0, 0, 0, 0, 1], bool)
    codes = [TAXONOMY[c] for c in outcome(s, margin, onset, unresolved)]
    assert codes == ["kept", "before_fault", "after_fault", "before_fault", "beyond_budget", "unresolved"]

    rng = np.random.default_rng(0)
    strata = np.repeat([0, 1, 2], [100, 50, 10])
    idx = stratified_sample(rng, strata, np.ones(160, bool), 32)
    assert len(set(idx)) == 32 and np.bincount(strata[idx]).tolist() == [20, 10, 2]
    assert stratified_sample(rng, strata, strata == 2, 32).tolist() == list(range(150, 160))


def test_difference_interval_large_sample_is_the_normal_interval():
    d = difference_interval(600_000, 1_000_000, 500_000, 1_000_000)
    half = 1.959963984540054 * np.sqrt(0.6 * 0.4 / 1e6 + 0.5 * 0.5 / 1e6)
    assert d["difference"] == pytest.approx(0.1)
    np.testing.assert_allclose(d["interval_95"], (0.1 - half, 0.1 + half), rtol=1e-4)


def test_feasible_draws_are_the_first_feasible_candidates_with_their_feasibility():
    """The screened draws are the candidates of the same key with margin ≥ 0, in order, and the
    feasibility record handed back is the one ``feasibility`` gives the kept draws."""
    spec = SPEC_PRESETS["fault_tolerance"]  # 100 s: the kept draws' chunk (8 × 101 grid times) is compiled above
    key = jax.random.PRNGKey(4)
    n = 6
    scenarios, params, feas = u.analysis.feasible_draws(key, n, spec)
    candidates, cand_params = u.sample_scenarios(key, int(np.ceil(1.25 * n)) + 8, spec)
    order = np.flatnonzero(feasibility(candidates)["budget_margin"] >= 0)[:n]
    assert order.size == n and np.all(feas["budget_margin"] >= 0)
    np.testing.assert_array_equal(params["fault_type"], np.asarray(cand_params["fault_type"])[order])
    np.testing.assert_array_equal(np.asarray(scenarios.eta0), np.asarray(candidates.eta0)[order])
    again = feasibility(scenarios)
    for k in again:
        np.testing.assert_array_equal(feas[k], again[k])
    np.testing.assert_array_equal(params["budget_margin"], feas["budget_margin"])
    sc2, p2 = u.analysis.sample_feasible(key, n, spec)  # the same draws without the record
    np.testing.assert_array_equal(np.asarray(sc2.eta0), np.asarray(scenarios.eta0))
    np.testing.assert_array_equal(p2["budget_margin"], params["budget_margin"])


def test_the_jax_minimax_share_is_the_lp_and_differentiable():
    """``minimax_share`` (jnp) equals the numpy LP on random allocations and demands, lost thrusters
    included, and its gradient with respect to τ equals central differences (a unique optimal vertex)."""
    from uasnn_jax.analysis.budget import minimax_share

    rng = np.random.default_rng(4)
    B0 = np.asarray(thruster_matrix())
    k = np.where(rng.random((5, 8)) < 0.3, rng.random((5, 8)), 0.0)
    k[0, 2] = 1.0  # a total loss
    B = np.asarray(effective_allocation(B0, 60.0, k))
    tau = rng.normal(0, 40.0, (5, 7, 6))
    t_np, _ = minimax_thrust(B, tau)
    t_jx = np.asarray(minimax_share(jnp.asarray(B), jnp.asarray(tau)))
    np.testing.assert_allclose(t_jx, t_np, rtol=1e-12)
    f = lambda v: minimax_share(jnp.asarray(B[1]), v[None])[0]
    v = jnp.asarray(tau[1, 0])
    g = np.asarray(jax.grad(f)(v))
    h = 1e-6
    fd = [(float(f(v.at[i].add(h))) - float(f(v.at[i].add(-h)))) / (2 * h) for i in range(6)]
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-9)
    assert np.abs(g).max() > 0
