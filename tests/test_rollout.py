"""The rollout: reference numbers, transformations (jit/vmap/grad), precision, retracing."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import uasnn_jax as u
from helpers import GAINS, SHORT, assert_trees_close, short_scenario
from uasnn_jax import SamplerSpec, sample_scenarios
from uasnn_jax.sim import rollout as rollout_module
from uasnn_jax.sim.batch import rollout_batch_on
from uasnn_jax.sim.rollout import metrics_config
from uasnn_jax.sim.scan import RolloutOptions


def _options(checkpoint_every):
    """Metrics only, through JAX's own reverse mode (None) or the discrete adjoint in chunks of k."""
    if checkpoint_every is None:
        return RolloutOptions(metrics_only=True)
    return RolloutOptions(metrics_only=True, adjoint="discrete", checkpoint_every=checkpoint_every)


@pytest.fixture(scope="module")
def straight_incipient():
    sc = u.paper_scenario("straight", "incipient", current_amplitude=0.25)
    return sc, u.simulate(sc, GAINS)


def test_reference_numbers_of_spec_section_9(straight_incipient):
    """docs/model.md §9: numbers from an independent implementation of the same model."""
    _, ro = straight_incipient
    s = u.Summary.of(ro).row()
    assert not (s["violated"] or s["singular"] or s["diverged"])
    assert s["max_ratio"] == pytest.approx(0.89, abs=0.01)
    assert all(53.0 < t < 55.0 for t in s["settling_time"])
    np.testing.assert_allclose(s["final_abs_error"], 0.0055, atol=2e-4)
    assert s["kappa1_min"] >= 0.053 and s["kappa2_min"] == pytest.approx(0.578, abs=2e-3)
    assert s["kappa3"] == pytest.approx(0.095)
    assert s["stiffness"] == pytest.approx(1.46, abs=0.02)
    assert s["za_norm_max"] <= 0.002 + 1e-12
    assert all(s["no_sign_change"])


def test_trace_fields_and_za_never_grows(straight_incipient):
    sc, rollout = straight_incipient
    ro = rollout.trace
    n = sc.n_steps
    for name in ("t", "eta", "nu", "eta_d", "e", "rho", "u", "u_c", "D", "law.D_hat", "law.z_a", "k_fault"):
        arr = np.asarray(ro.law.D_hat if name == "law.D_hat" else ro.law.z_a if name == "law.z_a" else getattr(ro, name))
        assert arr.shape[0] == n and np.all(np.isfinite(arr)), name
    norms = np.linalg.norm(np.asarray(ro.law.z_a), axis=1)
    assert np.all(np.diff(norms) <= 1e-15) and norms[0] == pytest.approx(2e-3)
    assert np.all(np.abs(np.asarray(ro.u_c)) <= 60.0 + 1e-9)
    np.testing.assert_allclose(np.asarray(ro.e), np.asarray(ro.eta - ro.eta_d))
    np.testing.assert_allclose(np.asarray(ro.law.D_hat[0]), 0.0, atol=1e-12)  # z_D(0) = −K₁ s(0)


def test_literal_current_fails_cleanly():
    """A = 2 m/s exceeds the thrusters (docs/model.md §2): the x-axis leaves its envelope at ≈ 17.85 s."""
    sc = short_scenario("straight", "incipient", current_amplitude=2.0)
    rollout = u.simulate(sc, GAINS)
    ro = rollout.trace
    s = u.Summary.of(rollout).row()
    assert s["violated"] and not s["diverged"]
    assert s["t_end"] == pytest.approx(17.85, abs=0.1)
    assert s["max_ratio"] < 1.0  # metrics come from the valid part only
    eta = np.asarray(ro.eta)
    assert np.all(np.isfinite(eta))
    held = np.asarray(ro.t) >= s["t_end"]
    assert np.all(eta[held] == eta[held][0])  # the last valid state is held
    assert not np.asarray(ro.alive)[held].any()


@pytest.mark.slow
def test_save_every_and_metrics_only_agree(straight_incipient):
    sc = short_scenario("straight", "abrupt")
    full = u.simulate(sc, GAINS)
    sparse = u.simulate(sc, GAINS, save_every=10)
    lean = u.simulate(sc, GAINS, metrics_only=True)
    every_10th = jax.tree_util.tree_map(lambda x: x[::10], full.trace)
    assert_trees_close(sparse.trace, every_10th)
    assert lean.trace is None
    assert_trees_close(full.metrics, lean.metrics)
    assert_trees_close(full.status, lean.status)


def test_unsettled_integral_is_the_sum_over_the_trace():
    """int_unsettled2 = Σ over recorded steps with t ≥ settle_by of dt Σ_i (|e_i| − 0.01)₊², and 0 from
    the last unsettled time on (tf20: settles inside the short horizon)."""
    sc = short_scenario("straight", "abrupt", envelope="tf20")
    r = u.simulate(sc, GAINS, settle_by=5.0)
    t, e, alive = np.asarray(r.trace.t), np.asarray(r.trace.e), np.asarray(r.trace.alive)
    late = (t >= 5.0) & alive
    expected = float(sc.dt) * np.sum(np.maximum(np.abs(e[late]) - 0.01, 0.0) ** 2)
    assert expected > 0  # not settled 5 s in
    assert float(r.metrics.int_unsettled2) == pytest.approx(expected, rel=1e-12)
    last = float(np.max(r.metrics.last_unsettled))
    assert last < SHORT - 1.0
    settled = u.simulate(sc, GAINS, settle_by=last + float(sc.dt), metrics_only=True)
    assert float(settled.metrics.int_unsettled2) == 0.0
    assert float(u.simulate(sc, GAINS, settle_by=last, metrics_only=True).metrics.int_unsettled2) > 0


@pytest.mark.slow  # under vmap every sub-stepping level runs (a cond becomes a select); the SoA test below covers vmap
def test_vmap_equals_python_loop():
    kw = dict(duration=SHORT)
    scenarios = [
        u.paper_scenario("straight", "incipient", current_amplitude=0.25, **kw),
        u.paper_scenario("spiral", "abrupt", current_amplitude=0.5, faulty_thruster=3, **kw),
        u.paper_scenario("straight", "intermittent", current_amplitude=1.0, faulty_thruster=6, **kw),
        u.paper_scenario("straight", "none", controller="ppc", u_max=85.0,
                         initial_error=(-1.0, 0.5, -1.2, 1.0, -0.7, 0.3), **kw),
        u.paper_scenario("spiral", "incipient", envelope="tf20", current_amplitude=0.0, faulty_thruster=7, **kw),
        u.paper_scenario("straight", "abrupt", controller="tsppc_variant", current_amplitude=0.75, faulty_thruster=1,
                         **kw),
        u.paper_scenario("spiral", "intermittent", controller="ppc", current_amplitude=0.3, **kw),
        u.paper_scenario("straight", "none", controller="tsppc_no_aux", model_error=-0.1, **kw),
    ]  # 8 scenarios: a batch the size of the thruster axis (see also the structure-of-arrays test)
    batch = u.stack_scenarios(scenarios)
    batched = u.simulate_batch(batch, GAINS, save_every=10)
    jitted = jax.jit(jax.vmap(lambda sc: u.simulate(sc, GAINS, save_every=10)))(batch)
    for i, sc in enumerate(scenarios):
        single = u.simulate(sc, GAINS, save_every=10)
        for name in ("eta", "u_c", "D_hat", "z_a"):
            np.testing.assert_allclose(np.asarray(getattr(batched.trace, name)[i]),
                                       np.asarray(getattr(single.trace, name)), rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(np.asarray(getattr(jitted.trace, name)[i]),
                                       np.asarray(getattr(single.trace, name)), rtol=1e-9, atol=1e-12)
        assert u.Summary.of(batched).row(i)["max_ratio"] == pytest.approx(u.Summary.of(single).row()["max_ratio"])


@pytest.mark.slow  # its own traced batch program; per-scenario gains stay in the default run in test_montecarlo
def test_structure_of_arrays_batch_equals_one_by_one(n=6):
    """simulate_batch (batch axis last inside) on sampled scenarios, each under its own gains
    ((n, 6) fields: a sweep over gains), equals simulate of each under its gains, field by field.
    A batch of 6 is the size where a (6,)-shaped array mistaken for a batch would broadcast
    silently instead of failing (a batch of 8 with shared gains, the thruster axis, and
    vmap(simulate) are in test_vmap_equals_python_loop, whose compiled single rollout this test
    reuses)."""
    batch, _ = sample_scenarios(jax.random.PRNGKey(n), n, SamplerSpec(duration=SHORT))
    scale = np.linspace(0.6, 1.6, n)
    sets = [u.make_gains(lam=0.125 * c, P=0.1 / c, K1=0.5 * c, K2=0.8 * c**2, K3=0.6 + c, K4=0.1 * c) for c in scale]
    soa = u.simulate_batch(batch, u.stack_gains(sets), save_every=10)
    for i in range(n):
        one = u.simulate(jax.tree_util.tree_map(lambda x: x[i], batch), sets[i], save_every=10)
        assert_trees_close(jax.tree_util.tree_map(lambda x: x[i], (soa.trace, soa.metrics, soa.status)),
                           (one.trace, one.metrics, one.status), rtol=1e-10, atol=1e-12)
    assert len({float(m) for m in soa.metrics.law.kappa3}) == n  # each scenario ran under its own gains



@pytest.mark.slow
def test_a_batch_in_blocks_equals_the_batch_in_one_block():
    """rollout_batch cuts a batch into blocks of scenarios run one after the other (the last padded):
    each scenario's trace, metrics and status are those of the whole batch flown as one block, with
    per-scenario gains cut with their scenarios."""
    from uasnn_jax.sim.batch import rollout_batch

    n = 11  # three blocks of 4, the last padded by one
    batch, _ = sample_scenarios(jax.random.PRNGKey(3), n, SamplerSpec(duration=2.0))
    cfg = metrics_config(batch)
    sets = u.stack_gains([u.make_gains(K1=0.5 + 0.05 * i) for i in range(n)])
    options = RolloutOptions(save_every=10)
    whole = jax.jit(lambda s, g: rollout_batch(s, g, cfg, options, block=n))(batch, sets)
    blocks = jax.jit(lambda s, g: rollout_batch(s, g, cfg, options, block=4))(batch, sets)
    assert_trees_close(blocks, whole, rtol=1e-12, atol=1e-12)


@pytest.mark.slow
def test_the_gradient_of_a_batch_in_blocks_equals_that_of_one_block():
    """Reverse mode through the blocks (``lax.map``): the gradient with respect to shared gains sums every
    block's part (the padded rows contribute nothing)."""
    from uasnn_jax.sim.batch import rollout_batch

    n = 11
    batch, _ = sample_scenarios(jax.random.PRNGKey(3), n, SamplerSpec(duration=SHORT))
    cfg = metrics_config(batch)
    loss = lambda g, block: jnp.sum(rollout_batch(batch, g, cfg, RolloutOptions(metrics_only=True),
                                                  block=block).metrics.int_epsilon2)
    assert_trees_close(jax.grad(loss)(GAINS, 4), jax.grad(loss)(GAINS, n), rtol=1e-10, atol=1e-12)

@pytest.mark.slow  # the tuning tests cover step remat too: forward mode (no remat) = reverse with remat
def test_checkpointed_gradient_equals_plain(monkeypatch):
    """No remat, every step rematerialised (the default under STEP_REMAT_BYTES), and steps and
    chunks rematerialised (forced by a zero budget): the same gradient."""
    from uasnn_jax.sim import scan

    sc = u.paper_scenario("spiral", "none", current_amplitude=0.25, duration=2.0)

    def loss(gains, k):
        adjoint = "autodiff" if k is None else "discrete"
        return u.simulate(sc, gains, metrics_only=True, adjoint=adjoint, checkpoint_every=k).metrics.int_epsilon2

    plain = jax.grad(loss)(GAINS, None)
    steps = jax.grad(loss)(GAINS, 20)
    monkeypatch.setattr(scan, "STEP_REMAT_BYTES", 0)
    chunks = jax.grad(loss)(GAINS, 10)  # another chunk length: a new trace, under the zero budget
    for remat in (steps, chunks):
        for a, b in zip(jax.tree_util.tree_leaves(plain), jax.tree_util.tree_leaves(remat)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-10)


@pytest.mark.slow  # ≈ 2.5 min on 2 cores: JAX's reverse mode of the forward rollout is the large program the adjoint replaces
def test_adjoint_gradient_equals_jax_reverse_mode_on_a_stiff_batch():
    """The reverse-mode step's adjoint (``checkpoint_every``) against JAX's reverse mode of the
    forward rollout (no checkpoint_every), on a batch whose scenarios take one step, 8 or 64 sub-steps
    (each its own K₂), for the gains and for scenario fields: dt, the envelope (through the tabulated
    signals), the current and the initial pose."""
    scenarios = u.stack_scenarios([u.paper_scenario("spiral", f, current_amplitude=0.1 * j + 0.1, duration=1.5)
                                   for j, f in enumerate(("abrupt", "incipient", "intermittent", "none"))])
    gains = u.stack_gains([u.replace(GAINS, K2=GAINS.K2 * 0 + k) for k in (float(GAINS.K2[0]), 3e2, 1e3, 1e4)])
    cfg = metrics_config(scenarios, mu2=10.0)

    def loss(fields, g, k):
        dt, rho0, amplitude, eta0 = fields
        sc = u.replace(scenarios, dt=dt, eta0=eta0, envelope=u.replace(scenarios.envelope, rho0=rho0),
                       current=u.replace(scenarios.current, amplitude=amplitude))
        m = rollout_batch_on(sc, g, cfg, _options(k)).metrics
        return jnp.sum(m.int_epsilon2) + 1e-4 * jnp.sum(m.int_uc2) + jnp.sum(m.int_e2)

    fields = (scenarios.dt, scenarios.envelope.rho0, scenarios.current.amplitude, scenarios.eta0)
    grad = jax.jit(jax.grad(loss, argnums=(0, 1)), static_argnums=2)
    plain, adjoint = grad(fields, gains, None), grad(fields, gains, 10)
    counts = rollout_batch_on(scenarios, gains, cfg, _options(None)).metrics.substepped_steps
    assert float(counts[0]) == 0 and np.all(np.asarray(counts[1:]) > 100)
    assert np.asarray(rollout_batch_on(scenarios, gains, cfg, _options(None)).metrics.stiffness)[-1] > 16
    for a, b in zip(jax.tree_util.tree_leaves(plain), jax.tree_util.tree_leaves(adjoint)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-10, atol=1e-12 * float(np.max(np.abs(a))))


@pytest.mark.slow  # ≈ 1 min on 2 cores: JAX's reverse mode of the forward rollout, in float32
def test_adjoint_gradient_in_float32():
    """The reverse-mode step's adjoint in float32, a plain and a stiff scenario (K₂ = 300, every step
    sub-stepped), against JAX's reverse mode of the forward rollout in float32: finite and equal to
    float32 round-off."""
    scenarios = u.stack_scenarios([u.paper_scenario("spiral", f, current_amplitude=0.2, duration=2.0, dtype=jnp.float32)
                                   for f in ("abrupt", "none")])
    g32 = u.paper_gains(jnp.float32)
    gains = u.stack_gains([g32, u.replace(g32, K2=g32.K2 * 0 + 300.0)])
    cfg = metrics_config(scenarios, mu2=10.0)

    def loss(g, k):
        m = rollout_batch_on(scenarios, g, cfg, _options(k)).metrics
        return jnp.sum(m.int_epsilon2) + 1e-4 * jnp.sum(m.int_uc2), m.substepped_steps

    grad = jax.jit(jax.grad(loss, has_aux=True), static_argnums=1)
    (plain, counts), (adjoint, _) = grad(gains, None), grad(gains, 10)
    assert float(counts[0]) == 0 and float(counts[1]) == 200
    for a, b in zip(jax.tree_util.tree_leaves(plain), jax.tree_util.tree_leaves(adjoint)):
        assert b.dtype == jnp.float32 and np.all(np.isfinite(np.asarray(b)))
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-4, atol=1e-5 * float(np.max(np.abs(a))))


@pytest.mark.slow  # two programs of 2000 steps: ≈ 30 s; test_adjoint_gradient_in_float32 covers float32 by default
def test_float32_close_to_float64():
    sc64 = u.paper_scenario("straight", "abrupt", current_amplitude=0.25, duration=60.0)
    sc32 = u.paper_scenario("straight", "abrupt", current_amplitude=0.25, duration=60.0, dtype=jnp.float32)
    r64 = u.simulate(sc64, GAINS, save_every=100)
    r32 = u.simulate(sc32, u.paper_gains(jnp.float32), save_every=100)
    assert r32.trace.eta.dtype == jnp.float32 and r32.metrics.max_ratio.dtype == jnp.float32
    s32, s64 = u.Summary.of(r32).row(), u.Summary.of(r64).row()
    assert not s32["violated"] and not s32["diverged"]
    assert s32["max_ratio"] == pytest.approx(s64["max_ratio"], rel=1e-3)
    np.testing.assert_allclose(np.asarray(r32.trace.e), np.asarray(r64.trace.e), atol=2e-4)
    np.testing.assert_allclose(s32["settling_time"], s64["settling_time"], atol=0.05)


def test_new_scenario_of_same_shapes_does_not_retrace():
    """Scenarios, controllers and gains are data: a new one of the same shapes reuses the
    compiled rollout (the jit cache does not grow)."""
    a = short_scenario("straight", "incipient")
    b = short_scenario("spiral", "abrupt", current_amplitude=0.7, faulty_thruster=5, u_max=85.0, controller="ppc")
    u.simulate(a, GAINS, metrics_only=True)
    before = rollout_module._rollout_jit._cache_size()
    jax.block_until_ready(u.simulate(b, u.make_gains(K2=0.9), metrics_only=True))
    assert rollout_module._rollout_jit._cache_size() == before
    u.simulate(short_scenario(duration=SHORT / 2), GAINS, metrics_only=True)  # a new horizon is a new shape
    assert rollout_module._rollout_jit._cache_size() == before + 1


def test_the_quick_program_agrees_with_the_optimised_one_and_is_refused_under_a_trace():
    """``optimise=False`` (XLA's level 0) flies the same closed loop: the same verdict and events, the
    metrics equal to round-off; under a trace, where it would change nothing, it is refused."""
    sc = short_scenario("spiral", "intermittent")
    quick = u.simulate(sc, GAINS, metrics_only=True, optimise=False)
    optimised = u.simulate(sc, GAINS, metrics_only=True)
    assert_trees_close(quick.status, optimised.status)
    assert_trees_close(quick.metrics, optimised.metrics, rtol=1e-11, equal_nan=True)
    with pytest.raises(ValueError, match="optimise: must be True or False"):
        u.simulate(sc, GAINS, metrics_only=True, optimise=1)
    with pytest.raises(ValueError, match="optimise: False sets how this call's own program is compiled"):
        jax.jit(lambda g: u.simulate(sc, g, metrics_only=True, optimise=False).metrics.max_ratio)(GAINS)


def test_sign_branch_with_positive_delta():
    """With δ > 0 the band of a negative e(0) is (−1, δ): its hi > 0 must not flip the branch."""
    sc = short_scenario("straight", "none")
    sc = u.replace(sc, envelope=u.replace(sc.envelope, delta=jnp.full((6,), 0.5)))
    s = u.Summary.of(u.simulate(sc, GAINS, metrics_only=True)).row()
    assert not s["violated"]
    assert all(s["no_sign_change"])  # e(0) = (−1.5, −1.5, −1.5, 1.5, 1.5, 1.5): e keeps its sign


def test_stiff_steps_are_substepped_and_converge():
    """K₂ = 10⁴ makes the loop stiff from the start (indicator ≈ 200 at dt = 0.01): those steps are
    sub-stepped, and the rollout at dt = 0.01 agrees with one at dt = 0.0025 (whose steps are 4×
    less stiff); the paper's gains are never sub-stepped, so their numbers are the plain RK4's."""
    stiff = u.replace(GAINS, K2=GAINS.K2 * 0 + 1e4)
    coarse = short_scenario("straight", "abrupt", duration=5.0)
    fine = short_scenario("straight", "abrupt", duration=5.0, dt=0.0025)  # 2000 steps: the SHORT rollout's shape
    with pytest.warns(RuntimeWarning, match="stiffness indicator"):
        a = u.simulate(coarse, stiff, metrics_only=True).metrics
        b = u.simulate(fine, stiff, metrics_only=True).metrics
    assert float(a.substepped_steps) > 100
    assert float(a.int_e2) == pytest.approx(float(b.int_e2), rel=3e-3)  # a left Riemann sum: first order in dt
    np.testing.assert_allclose(np.asarray(a.final_abs_error), np.asarray(b.final_abs_error), rtol=1e-3, atol=1e-7)
    assert float(u.simulate(short_scenario(), GAINS, metrics_only=True).metrics.substepped_steps) == 0


def _stiff_batch():
    """Scenarios, each under its own stiff gains (K₂ from 10² to 10⁴: some steps at the first
    sub-stepping level, some at the second): more stiff scenarios than a group of ``stepping.GROUP``
    rounds holds."""
    from uasnn_jax.sim.stepping import GROUP

    n = GROUP + 2
    sets = [u.replace(GAINS, K2=GAINS.K2 * 0 + k) for k in np.geomspace(1e2, 1e4, n)]
    faults = ("abrupt", "incipient", "intermittent")
    scenarios = [short_scenario("straight", faults[j % 3], duration=5.0, current_amplitude=0.1 * j) for j in range(n)]
    return scenarios, sets


def _equals_singles(rollout, scenarios, sets):
    with pytest.warns(RuntimeWarning, match="stiffness indicator"):
        singles = [u.simulate(sc, g, metrics_only=True) for sc, g in zip(scenarios, sets)]
    for j, one in enumerate(singles):
        assert_trees_close(jax.tree_util.tree_map(lambda x: x[j], (rollout.metrics, rollout.status)),
                           (one.metrics, one.status), rtol=1e-10, atol=1e-12)


@pytest.mark.slow
def test_substepping_in_a_batch_with_more_stiff_scenarios_than_slots():
    """The stiff batch (``_stiff_batch``) is sub-stepped over several rounds and groups; each
    scenario equals simulate of it alone under its gains (the compiled rollout of the test above)."""
    from uasnn_jax.sim.stepping import SUBSTEPPING

    scenarios, sets = _stiff_batch()
    with pytest.warns(RuntimeWarning, match="stiffness indicator"):
        batch = u.simulate_batch(u.stack_scenarios(scenarios), u.stack_gains(sets), metrics_only=True)
    assert np.all(np.asarray(batch.metrics.substepped_steps) > 100)
    assert np.sum(np.asarray(batch.metrics.stiffness) > SUBSTEPPING[1][0]) >= 2  # the second level is exercised
    _equals_singles(batch, scenarios, sets)


@pytest.mark.slow
def test_substepping_in_the_gradients_rollout_equals_single_rollouts():
    """With adjoint="discrete" the rollout takes the reverse-mode step (``sim.adjoint``), which
    sub-steps its stiff scenarios gathered, as the forward step does: each scenario of the stiff
    batch equals simulate of it alone (the forward rollout's sub-steps)."""
    scenarios, sets = _stiff_batch()
    with pytest.warns(RuntimeWarning, match="stiffness indicator"):
        wide = u.simulate_batch(u.stack_scenarios(scenarios), u.stack_gains(sets), metrics_only=True, adjoint="discrete",
                              checkpoint_every=10)
    _equals_singles(wide, scenarios, sets)
