"""backend's vectorised float64 sine, cosine and logarithm against numpy's (libm's), and their derivatives;
its small-matrix inverse against numpy's LAPACK."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from uasnn_jax.backend import REDUCTION_LIMIT, log, sin_cos


def _ulps(got, want):
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    return np.abs(got - want) / np.spacing(np.maximum(np.abs(want), np.finfo(np.float64).tiny))


@pytest.mark.parametrize("limit", [1.0, 100.0, 1e4])
def test_sin_cos_within_one_ulp_of_libm(limit):
    x = np.random.default_rng(0).uniform(-limit, limit, 200_000)
    s, c = jax.jit(sin_cos)(jnp.asarray(x))
    assert _ulps(s, np.sin(x)).max() <= 1.0 and _ulps(c, np.cos(x)).max() <= 1.0


def test_sin_cos_up_to_and_beyond_the_exact_reduction():
    rng = np.random.default_rng(1)
    x = rng.uniform(-REDUCTION_LIMIT, REDUCTION_LIMIT, 100_000)
    s, c = jax.jit(sin_cos)(jnp.asarray(x))
    for got, want in ((s, np.sin(x)), (c, np.cos(x))):
        # the reduction's error, ≈ |x| 2⁻⁸⁵, is absolute: near a zero of sin or cos it is many ulps
        assert np.abs(np.asarray(got) - want).max() <= np.spacing(1.0)
        assert _ulps(got, want)[np.abs(want) > 1e-3].max() <= 3.0
    # beyond it, whole turns are removed in float64 first: an absolute error of order ulp(x)
    big = rng.uniform(REDUCTION_LIMIT, 1e9, 10_000) * rng.choice([-1.0, 1.0], 10_000)
    s, c = jax.jit(sin_cos)(jnp.asarray(big))
    bound = 8 * np.spacing(np.abs(big))
    assert np.all(np.abs(np.asarray(s) - np.sin(big)) <= bound) and np.all(np.abs(np.asarray(c) - np.cos(big)) <= bound)
    s, c = jax.jit(sin_cos)(jnp.asarray([np.inf, -np.inf, np.nan, 0.0]))
    assert np.all(np.isnan(np.asarray(s[:3]))) and np.all(np.isnan(np.asarray(c[:3])))
    assert float(s[3]) == 0.0 and float(c[3]) == 1.0


def test_log_within_one_ulp_of_libm_and_its_special_values():
    x = np.exp(np.random.default_rng(2).uniform(np.log(1e-300), np.log(1e300), 200_000))
    near_one = 1.0 + np.random.default_rng(3).uniform(-1e-6, 1e-6, 50_000)
    for v in (x, near_one):
        assert _ulps(jax.jit(log)(jnp.asarray(v)), np.log(v)).max() <= 1.0
    got = np.asarray(jax.jit(log)(jnp.asarray([0.0, -1.0, np.inf, np.nan, 1.0])))
    assert got[0] == -np.inf and np.isnan(got[1]) and got[2] == np.inf and np.isnan(got[3]) and got[4] == 0.0


def test_derivatives_are_those_of_sine_cosine_and_logarithm():
    x = jnp.linspace(-7.0, 7.0, 101)
    (s, c), (ds, dc) = jax.jvp(sin_cos, (x,), (jnp.ones_like(x),))
    assert _ulps(ds, np.cos(np.asarray(x))).max() <= 1.0 and _ulps(dc, -np.sin(np.asarray(x))).max() <= 1.0
    # second derivative through the rule: d²/dx² sin = −sin
    d2 = jax.vmap(jax.grad(jax.grad(lambda v: sin_cos(v)[0])))(x)
    assert _ulps(d2, -np.sin(np.asarray(x))).max() <= 1.0
    y = jnp.linspace(0.1, 50.0, 101)
    np.testing.assert_allclose(np.asarray(jax.vmap(jax.grad(log))(y)), 1.0 / np.asarray(y), rtol=1e-15)


def test_float32_takes_jax_own_functions():
    x = jnp.linspace(-3.0, 3.0, 11, dtype=jnp.float32)
    s, c = sin_cos(x)
    assert np.array_equal(np.asarray(s), np.asarray(jnp.sin(x))) and np.array_equal(np.asarray(c), np.asarray(jnp.cos(x)))
    assert np.array_equal(np.asarray(log(x + 4)), np.asarray(jnp.log(x + 4)))


def test_small_inverse_is_numpys_inverse_and_determinant():
    """Gauss–Jordan with partial pivoting against numpy's LAPACK inverse and determinant on random 6×6
    matrices, one needing a row exchange at every column (a permuted triangular matrix with a zero
    leading entry); a singular matrix gives det 0 and a finite inverse; the gradient of a sum of the
    inverse's entries is the closed form −A⁻ᵀ 1 1ᵀ A⁻ᵀ."""
    from uasnn_jax.backend import small_inverse

    rng = np.random.default_rng(0)
    A = rng.normal(size=(64, 6, 6))
    A[0] = np.triu(rng.normal(size=(6, 6)) + 3 * np.eye(6))[[5, 0, 1, 2, 3, 4]]  # zero pivot unless exchanged
    inverse = jax.jit(small_inverse)  # one program for every call below (op by op, each step dispatches)
    inv, det = (np.asarray(x) for x in inverse(jnp.asarray(A)))
    np.testing.assert_allclose(inv, np.linalg.inv(A), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(det, np.linalg.det(A), rtol=1e-10)
    singular = A[1].copy()
    singular[3] = singular[0] + 2 * singular[2]
    s_inv, s_det = inverse(jnp.asarray(np.stack([singular] * 64)))
    s_inv, s_det = s_inv[0], s_det[0]
    assert abs(float(s_det)) < 1e-12 * np.prod(np.linalg.norm(singular, axis=0)) and np.all(np.isfinite(s_inv))
    g = np.asarray(jax.jit(jax.grad(lambda a: jnp.sum(small_inverse(a)[0])))(jnp.asarray(A[2])))
    Ai = np.linalg.inv(A[2])
    np.testing.assert_allclose(g, -Ai.T @ np.ones((6, 6)) @ Ai.T, rtol=1e-9, atol=1e-9)
