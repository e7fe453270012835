"""Envelopes (3), (5)–(6) against their closed forms, and the error transformation (12)–(21)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from uasnn_jax.control import exponential_envelope, finite_time_envelope, paper_envelope
from uasnn_jax.control.envelope import envelope, finite_time_coefficients
from uasnn_jax.control.transform import error_state, transform, transform_inv

RHO0, RHO_INF, K = 1.8, 0.011, 0.08


def closed_form(t, tf):
    """ρ, ρ̇ (the paper's (7)) and ρ̈ of (5), differentiated by hand."""
    a1, a2, a3, a4 = (float(a) for a in finite_time_coefficients(RHO0, RHO_INF, K, tf))
    w = math.pi / (2 * tf)
    rho = a1 + a2 * np.sin(w * t) + a3 * np.cos(w * t) + a4 * np.exp(-K * t)
    rho_dot = (2 * tf * K**2 / math.pi) * a4 * math.exp(-K * tf) * np.cos(w * t) \
        + K * a4 * math.exp(-K * tf) * np.sin(w * t) - K * a4 * np.exp(-K * t)
    rho_ddot = -a2 * w**2 * np.sin(w * t) - a3 * w**2 * np.cos(w * t) + K**2 * a4 * np.exp(-K * t)
    return rho, rho_dot, rho_ddot


@pytest.mark.parametrize("tf", [80.0, 20.0])
def test_finite_time_envelope_values_and_derivatives(tf):
    env = paper_envelope("table3" if tf == 80 else "tf20")
    ts = np.linspace(0.0, tf, 401)
    rho, rho_dot, rho_ddot = jax.vmap(lambda t: envelope(env, t))(jnp.asarray(ts))
    ref = closed_form(ts, tf)
    for got, want in zip((rho, rho_dot, rho_ddot), ref):
        np.testing.assert_allclose(np.asarray(got)[:, 0], want, rtol=1e-9, atol=1e-12)
    assert float(rho[0, 0]) == pytest.approx(RHO0, abs=1e-12)
    assert float(rho[-1, 0]) == pytest.approx(RHO_INF, abs=1e-12)


@pytest.mark.parametrize("tf", [80.0, 20.0, 5.0])
def test_finite_time_envelope_c2_at_tf_and_monotone(tf):
    f = lambda t: finite_time_envelope(t, RHO0, RHO_INF, K, tf)
    d1, d2 = jax.grad(f), jax.grad(jax.grad(f))
    h = 1e-6
    for g in (f, d1, d2):  # left and right limits agree at t_f
        assert float(g(tf - h)) == pytest.approx(float(g(tf + h)), abs=1e-6)
    assert float(d1(tf - h)) == pytest.approx(0.0, abs=1e-6)
    assert float(d2(tf - h)) == pytest.approx(0.0, abs=1e-5)
    ts = jnp.linspace(0.0, tf, 2001)
    rho = np.asarray(f(ts))
    assert np.all(np.diff(rho) < 0) and np.all(rho > 0)
    assert float(f(tf + 10.0)) == pytest.approx(RHO_INF)


def test_exponential_envelope_closed_form():
    ts = np.linspace(0, 100, 11)
    np.testing.assert_allclose(np.asarray(exponential_envelope(jnp.asarray(ts), RHO0, RHO_INF, K)),
                               (RHO0 - RHO_INF) * np.exp(-K * ts) + RHO_INF, rtol=1e-12)
    env = paper_envelope("table3", finite_time=False)
    rho, rho_dot, rho_ddot = envelope(env, jnp.asarray(7.0))
    assert float(rho_dot[0]) == pytest.approx(-K * (RHO0 - RHO_INF) * math.exp(-7 * K))
    assert float(rho_ddot[0]) == pytest.approx(K**2 * (RHO0 - RHO_INF) * math.exp(-7 * K))


@pytest.mark.parametrize("lo,hi", [(0.0, 1.0), (-1.0, 0.0), (-0.3, 1.0), (-1.0, 0.5)])
def test_transform_roundtrip(lo, hi):
    z = jnp.linspace(lo, hi, 203)[1:-1]
    np.testing.assert_allclose(np.asarray(transform(transform_inv(z, lo, hi), lo, hi)), np.asarray(z),
                               rtol=1e-10, atol=1e-12)
    eps = jnp.linspace(-5, 5, 41)
    np.testing.assert_allclose(np.asarray(transform_inv(transform(eps, lo, hi), lo, hi)), np.asarray(eps),
                               rtol=1e-8, atol=1e-9)
    # (12) as printed, for the e(0) ≥ 0 branch with δ = −lo
    if hi == 1.0:
        delta = -lo
        printed = (jnp.exp(eps) - delta * jnp.exp(-eps)) / (jnp.exp(eps) + jnp.exp(-eps))
        np.testing.assert_allclose(np.asarray(transform(eps, lo, hi)), np.asarray(printed), rtol=1e-12)


@pytest.mark.parametrize("lo,hi", [(0.0, 1.0), (-1.0, 0.0), (-0.2, 1.0)])
def test_V_and_R_against_autodiff_of_epsilon(lo, hi):
    """ṡ = V + R ë with s = λ ε + ε̇, ε = S⁻¹(e(t)/ρ(t)): autodiff of the definition."""
    env = paper_envelope("tf20")
    lam = jnp.full((6,), 0.125)
    mid = 0.5 * (lo + hi)
    amp = 0.2 * (hi - lo)
    freq = jnp.arange(1.0, 7.0) * 0.3

    def e_of_t(t):  # a smooth error path that stays inside the band
        rho = envelope(env, t)[0]
        return rho * (mid + amp * jnp.sin(freq * t + 0.4))

    def eps_of_t(t):
        return transform_inv(e_of_t(t) / envelope(env, t)[0], lo, hi)

    def s_of_t(t):
        eps, eps_dot = jax.jvp(eps_of_t, (t,), (jnp.ones_like(t),))
        return lam * eps + eps_dot

    for t in (0.3, 5.0, 12.7, 19.9, 25.0):
        t = jnp.asarray(t)
        one = jnp.ones_like(t)
        e, e_dot = jax.jvp(e_of_t, (t,), (one,))
        e_ddot = jax.jvp(lambda tt: jax.jvp(e_of_t, (tt,), (one,))[1], (t,), (one,))[1]
        rho, rho_dot, rho_ddot = envelope(env, t)
        st = error_state(e, e_dot, rho, rho_dot, rho_ddot, lo, hi, lam)
        s, s_dot = jax.jvp(s_of_t, (t,), (one,))
        np.testing.assert_allclose(np.asarray(st.s), np.asarray(s), rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(np.asarray(st.V + st.r * e_ddot), np.asarray(s_dot), rtol=1e-9, atol=1e-9)
        r_auto = jax.jacfwd(lambda ee: transform_inv(ee / rho, lo, hi))(e).diagonal()
        np.testing.assert_allclose(np.asarray(st.r), np.asarray(r_auto), rtol=1e-10)
        assert np.all(np.asarray(st.r) > 0)
