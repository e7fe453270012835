"""Bad input: a clear ValueError that names the field and the bound, before tracing."""

import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import uasnn_jax as u

GAINS = u.paper_gains()


def short(**kw):
    kw.setdefault("current_amplitude", 0.25)
    kw.setdefault("duration", 1.0)
    return u.paper_scenario(**kw)


def test_paper_spiral_start_is_refused():
    """The paper's η(0) with η_d2 gives e_y(0) = −4 (outside ρ₀ = 1.8)."""
    with pytest.raises(ValueError, match=r"initial error: axis x.*Remark 2.*axis y.*outside the open band"):
        short(trajectory="spiral", eta0=(0, 0, 0, 1.5, 1.5, 1.5))


def test_zero_initial_error_with_zero_delta_is_refused():
    with pytest.raises(ValueError, match=r"axis x.*Remark 2"):
        short(initial_error=(0.0, -1.5, -1.5, 1.5, 1.5, 1.5))


def test_initial_error_outside_rho0():
    with pytest.raises(ValueError, match=r"axis psi"):
        short(initial_error=(-1.5, -1.5, -1.5, 1.5, 1.5, 1.9))


def test_singular_pitch_start():
    with pytest.raises(ValueError, match=r"θ.*singularity"):
        short(initial_error=(-1.5, -1.5, -1.5, 1.5, 1.565, 1.5))


@pytest.mark.parametrize("field,value,pattern", [
    ("K2", 0.0, r"gains.K2.*> 0"), ("lam", -0.1, r"gains.lam.*> 0"), ("K4", -1.0, r"gains.K4.*≥ 0"),
    ("P", math.nan, r"non-finite"),
])
def test_bad_gains(field, value, pattern):
    g = u.replace(GAINS, **{field: getattr(GAINS, field).at[2].set(value)})
    with pytest.raises(ValueError, match=pattern):
        u.simulate(short(), g)


@pytest.mark.parametrize("field,value,pattern", [
    ("rho0", -1.0, r"envelope.rho0.*ρ₀ > 0"),
    ("rho_inf", 2.0, r"envelope.rho_inf.*ρ_∞ < ρ₀"),
    ("rho_inf", 0.0, r"envelope.rho_inf.*ρ_∞ > 0"),
    ("k", 0.0, r"envelope.k.*k > 0"),
    ("tf", -5.0, r"envelope.tf.*t_f > 0"),
    ("delta", 1.5, r"envelope.delta.*δ ≤ 1"),
])
def test_bad_envelope(field, value, pattern):
    sc = short()
    env = u.replace(sc.envelope, **{field: getattr(sc.envelope, field).at[1].set(value)})
    with pytest.raises(ValueError, match=pattern):
        u.simulate(u.replace(sc, envelope=env), GAINS)


def test_bad_time_settings():
    with pytest.raises(ValueError, match=r"dt: must be > 0"):
        short(dt=0.0)
    with pytest.raises(ValueError, match=r"dt: must be > 0"):
        short(dt=-0.01)
    with pytest.raises(ValueError, match=r"duration: must be ≥ dt"):
        short(duration=0.001)
    with pytest.raises(ValueError, match=r"save_every.*dividing n_steps = 100"):
        u.simulate(short(), GAINS, save_every=7)
    with pytest.raises(ValueError, match=r"dt.*non-finite|dt: must be a finite"):
        short(dt=math.nan)
    with pytest.raises(ValueError, match=r"duration: 2.015 s is not a whole number of steps.*2.01 s or 2.02 s"):
        short(duration=2.015)
    with pytest.raises(ValueError, match=r"duration: 1e\+12 s at dt = 0.01 s is 1e\+14 steps"):
        short(duration=1e12)


def test_bad_faults():
    sc = short(fault="abrupt")
    with pytest.raises(ValueError, match=r"fault.thruster.*0 ≤ index ≤ 7"):
        u.simulate(u.replace(sc, fault=u.replace(sc.fault, thruster=sc.fault.thruster.at[0].set(8))), GAINS)
    with pytest.raises(ValueError, match=r"fault.severity.*0 ≤ k ≤ 1"):
        u.simulate(u.replace(sc, fault=u.replace(sc.fault, severity=sc.fault.severity.at[0].set(1.2))), GAINS)
    with pytest.raises(ValueError, match=r"faulty_thruster: must be an integer 0 ≤ index ≤ 7"):
        short(faulty_thruster=-1)
    with pytest.raises(ValueError, match=r"faulty_thruster: must be an integer.*got 2.5"):
        short(faulty_thruster=2.5)  # never truncated to 2


def test_nan_and_shapes_and_choices():
    sc = short()
    with pytest.raises(ValueError, match=r"scenario.*nu0.*non-finite"):
        u.simulate(u.replace(sc, nu0=sc.nu0.at[0].set(jnp.nan)), GAINS)
    with pytest.raises(ValueError, match=r"eta0: shape \(5,\)"):
        u.simulate(u.replace(sc, eta0=sc.eta0[:5]), GAINS)
    with pytest.raises(ValueError, match=r"u_max.*> 0"):
        short(u_max=0.0)
    with pytest.raises(ValueError, match=r"trajectory: unknown value 'circle'"):
        short(trajectory="circle")
    with pytest.raises(ValueError, match=r"current.amplitude.*A ≥ 0"):
        short(current_amplitude=-1.0)


def test_batched_scenarios_name_the_bad_one():
    good = short()
    bad = u.replace(good, eta0=good.eta0.at[1].set(good.eta0[1] - 0.5))  # e_y(0) = −2.0
    with pytest.raises(ValueError, match=r"scenario 1\): axis y"):
        u.simulate_batch(u.stack_scenarios([good, bad]), GAINS)


def test_simulate_batch_gains_shared_or_one_set_per_scenario():
    batch = u.stack_scenarios([short(), short()])
    three = jax.tree_util.tree_map(lambda g: jnp.stack([g, g, g]), GAINS)
    with pytest.raises(ValueError, match=r"gains.lam: shape \(3, 6\); a batch of 2 scenarios takes one gain set "
                                         r"shared by all \(every field \(6,\)\) or one per scenario"):
        u.simulate_batch(batch, three)
    mixed = u.replace(u.stack_gains([GAINS, GAINS]), K2=GAINS.K2)
    with pytest.raises(ValueError, match=r"gains.K2: shape \(6,\); a batch of 2"):
        u.simulate_batch(batch, mixed)
    bad = u.stack_gains([GAINS, u.replace(GAINS, K1=GAINS.K1.at[2].set(-0.5))])
    with pytest.raises(ValueError, match=r"gains.K1 \(scenario 1, axis z\): -0.5 violates > 0"):
        u.simulate_batch(batch, bad)


def test_step_size_unstable_at_the_start_is_refused():
    """dt = 1 s: the loop linearised at its start has a mode λ ≈ −3.27 1/s, and |R(dt λ)| > 1 for
    RK4's stability function R(z) = 1 + z + z²/2 + z³/6 + z⁴/24 (stable only for z ≥ −2.785 on the
    real axis): refused, naming a stable step."""
    from uasnn_jax.sim.checks import _rk4_gain
    from uasnn_jax.sim.stepping import RK4_STABILITY_LIMIT

    assert _rk4_gain(-RK4_STABILITY_LIMIT) == pytest.approx(1.0, abs=1e-12)
    with pytest.raises(ValueError, match=r"dt: 1 s makes RK4 unstable at the start.*λ = -3\.2\d+.*use dt ≤ 0\.85"):
        u.simulate(short(dt=1.0), GAINS)


def test_rk4_half_disc_lies_in_the_stability_region():
    """The screen's radius: |R| ≤ 1 on the boundary of the closed left half-disc of radius
    RK4_HALF_DISC (the arc, densely, and the imaginary segment, where |R(iy)|² = 1 − y⁶/72 + y⁸/576),
    hence inside it (maximum modulus); a slightly larger half-disc is not inside."""
    from uasnn_jax.sim.checks import RK4_HALF_DISC, _rk4_gain

    theta = np.linspace(np.pi / 2, 3 * np.pi / 2, 400_001)
    assert _rk4_gain(RK4_HALF_DISC * np.exp(1j * theta)).max() <= 1.0
    y = np.linspace(-RK4_HALF_DISC, RK4_HALF_DISC, 10_001)
    closed = np.sqrt(1 - y**6 / 72 + y**8 / 576)
    np.testing.assert_allclose(_rk4_gain(1j * y), closed, rtol=1e-13)
    assert closed.max() <= 1.0
    assert _rk4_gain(1.01 * RK4_HALF_DISC * np.exp(1j * theta)).max() > 1.0


def test_step_size_check_of_a_large_batch_names_the_unstable_scenario():
    """A batch above CHECK_BATCH runs the optimised linearisation, screened by ‖dt J‖_F: the one
    scenario at dt = 1 s among 39 at dt = 0.01 s is refused by its index, as it is alone."""
    from uasnn_jax.sim.checks import CHECK_BATCH, check_step_size

    fine = short(dt=0.01, duration=0.1)
    coarse = short(dt=1.0, duration=10.0)
    n = CHECK_BATCH + 8
    batch = u.stack_scenarios([coarse if i == 37 else fine for i in range(n)])
    with pytest.raises(ValueError, match=r"dt \(scenario 37\): 1 s makes RK4 unstable at the start.*"
                                         r"λ = -3\.2\d+.*use dt ≤ 0\.85"):
        u.simulate_batch(batch, GAINS, metrics_only=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing refused, nothing warned
        check_step_size(u.stack_scenarios([fine] * n), GAINS)


def test_stiff_start_warns_and_the_first_passage_is_recorded():
    """K₂ = 10⁴: the start's stiffness indicator (≈ 200) is past RK4's limit: a warning before the
    run; the rollout records when the indicator first passed the limit (t = 0) and how far inside
    the band the error was then (the initial ratio, computed independently)."""
    sc = short(fault="abrupt")
    stiff = u.replace(GAINS, K2=GAINS.K2 * 0 + 1e4)
    with pytest.warns(RuntimeWarning, match=r"stiffness indicator is 2\d\d at t = 0, past RK4's"):
        m = u.simulate(sc, stiff, metrics_only=True).metrics
    assert float(m.stiff_since) == 0.0
    assert float(m.ratio_when_stiff) == pytest.approx(float(u.sim.initial_envelope_ratio(sc)), rel=1e-12)
    calm = u.simulate(sc, GAINS, metrics_only=True).metrics  # the paper's gains never pass it
    assert np.isinf(float(calm.stiff_since)) and float(calm.ratio_when_stiff) == 0.0


def test_batched_and_unbatched_mix_ups_say_what_was_expected():
    sc = short()
    batch = u.stack_scenarios([sc, sc])
    with pytest.raises(ValueError, match=r"simulate: expects one scenario; got a batch of shape \(2,\).*simulate_batch"):
        u.simulate(batch, GAINS)
    with pytest.raises(ValueError, match=r"simulate_batch: expects a batch.*got one scenario.*use simulate"):
        u.simulate_batch(sc, GAINS)
    with pytest.raises(ValueError, match=r"simulate: gains must be a controller.*got list"):
        u.simulate(sc, [1.0] * 6)


def test_numpy_and_jnp_scalars_are_numbers():
    a = u.paper_scenario(dt=jnp.asarray(0.01), duration=np.float32(1.0))
    b = u.paper_scenario(dt=0.01, duration=1.0)
    assert a.n_steps == b.n_steps == 100 and float(a.dt) == float(b.dt)
    with pytest.raises(ValueError, match=r"dt: must be a finite number, got '0.01'"):
        u.paper_scenario(dt="0.01")
    with pytest.raises(ValueError, match=r"dt: must be a finite number, got True"):
        u.paper_scenario(dt=True)


@pytest.mark.slow  # compiles a traced rollout of its own
def test_trace_memory_is_estimated_and_guarded(monkeypatch):
    """The estimate is the recorded trace's real size; above half the machine's memory it is
    refused with the ways out (save_every, metrics_only, the chunked runner)."""
    from uasnn_jax.sim import checks

    sc = short(duration=0.5)
    trace = u.simulate(sc, GAINS, save_every=5).trace
    real = sum(np.asarray(leaf).size for leaf in jax.tree_util.tree_leaves(trace)) * 8
    assert checks.trace_bytes(sc, GAINS, save_every=5) == real
    monkeypatch.setattr(checks, "machine_memory", lambda: 2 * real - 8)
    with pytest.raises(ValueError, match=r"trace: recording 10 samples.*save_every.*metrics_only=True.*run_rollouts"):
        u.simulate(sc, GAINS, save_every=5)
    checks.check_trace_memory(sc, GAINS, save_every=10, metrics_only=False)  # half the samples fit
    checks.check_trace_memory(sc, GAINS, save_every=5, metrics_only=True)  # no trace: nothing to guard
