"""Physics: Coriolis skew-symmetry, kinematics, thruster matrix, current, RK4 order."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from uasnn_jax.physics import coriolis, kinematics, kinematics_inv, nominal_vehicle, perturb, thruster_matrix
from uasnn_jax.physics.current import body_current, paper_current
from uasnn_jax.sim.integrator import rk4_step
from uasnn_jax.physics.kinematics import attitude, attitude_transform, attitude_transform_inv, kinematics_apply, kinematics_inv_apply
from uasnn_jax.physics.vehicle import acceleration, restoring_force


def random_spd(key):
    A = jax.random.normal(key, (6, 6))
    return A @ A.T + 6 * jnp.eye(6)


@pytest.mark.parametrize("seed", range(5))
def test_coriolis_skew_and_energy_conservation(seed):
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    M = random_spd(k1)
    nu = 3.0 * jax.random.normal(k2, (6,))
    C = coriolis(M, nu)
    np.testing.assert_allclose(np.asarray(C + C.T), 0.0, atol=1e-12)
    assert abs(float(nu @ C @ nu)) < 1e-10 * float(jnp.sum(nu**2) * jnp.max(M))
    # Fossen's formula, written out for a diagonal mass matrix (eq 3.63 / m2c)
    Md = jnp.diag(jnp.arange(1.0, 7.0))
    u, v, w, p, q, r = [float(x) for x in nu]
    m1, m2, m3, m4, m5, m6 = range(1, 7)
    expected = np.array([
        [0, 0, 0, 0, m3 * w, -m2 * v],
        [0, 0, 0, -m3 * w, 0, m1 * u],
        [0, 0, 0, m2 * v, -m1 * u, 0],
        [0, m3 * w, -m2 * v, 0, m6 * r, -m5 * q],
        [-m3 * w, 0, m1 * u, -m6 * r, 0, m4 * p],
        [m2 * v, -m1 * u, 0, m5 * q, -m4 * p, 0],
    ])
    np.testing.assert_allclose(np.asarray(coriolis(Md, nu)), expected, atol=1e-12)


def elementary_rotation(axis, angle):
    c, s = math.cos(angle), math.sin(angle)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


@pytest.mark.parametrize("att", [(0.3, -0.7, 2.1), (1.5, 1.5, 1.5), (-0.2, 1.55, -3.0)])
def test_kinematics_closed_form(att):
    phi, theta, psi = att
    eta = jnp.asarray([1.0, 2.0, 3.0, phi, theta, psi])
    J = np.asarray(kinematics(eta))
    R = elementary_rotation("z", psi) @ elementary_rotation("y", theta) @ elementary_rotation("x", phi)
    np.testing.assert_allclose(J[:3, :3], R, atol=1e-12)
    T = np.array([[1, math.sin(phi) * math.tan(theta), math.cos(phi) * math.tan(theta)],
                  [0, math.cos(phi), -math.sin(phi)],
                  [0, math.sin(phi) / math.cos(theta), math.cos(phi) / math.cos(theta)]])
    np.testing.assert_allclose(J[3:, 3:], T, rtol=1e-10)
    np.testing.assert_allclose(J[:3, 3:], 0.0)
    np.testing.assert_allclose(np.asarray(attitude_transform_inv(eta[3:]) @ attitude_transform(eta[3:])),
                               np.eye(3), atol=1e-9)
    np.testing.assert_allclose(np.asarray(kinematics_inv(eta) @ kinematics(eta)), np.eye(6), atol=1e-9)
    x = jnp.asarray([0.3, -1.0, 2.0, 0.5, -0.2, 0.1])
    np.testing.assert_allclose(np.asarray(kinematics_apply(eta, x)), J @ np.asarray(x), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(kinematics_inv_apply(eta, kinematics_apply(eta, x))), np.asarray(x),
                               atol=1e-9)
    # T⁻¹ maps Euler rates to body rates: check it against finite differences of R
    w = np.array([0.3, -0.2, 0.5])
    theta_dot = np.asarray(attitude_transform(eta[3:]) @ w)
    h = 1e-6
    att2 = np.array(att) + h * theta_dot
    R2 = elementary_rotation("z", att2[2]) @ elementary_rotation("y", att2[1]) @ elementary_rotation("x", att2[0])
    S = R.T @ (R2 - R) / h  # ≈ S(ω_b)
    np.testing.assert_allclose([S[2, 1], S[0, 2], S[1, 0]], w, atol=1e-4)


def test_thruster_matrix_rank_and_null_space():
    B = np.asarray(thruster_matrix())
    assert B.shape == (6, 8)
    assert np.linalg.matrix_rank(B) == 6
    sv = np.linalg.svd(B, compute_uv=False)
    assert sv.min() > 0.3
    _, _, Vt = np.linalg.svd(B)
    null = Vt[6:]
    assert null.shape[0] == 2
    np.testing.assert_allclose(B @ null.T, 0.0, atol=1e-12)
    # column 1 by hand: d = (1, −1, 0)/√2 at r = (0.6, 0.45, 0): r × d = (0, 0, −1.05/√2)
    np.testing.assert_allclose(B[:, 0], np.array([1, -1, 0, 0, 0, -1.05]) / math.sqrt(2), atol=1e-12)


def test_restoring_force_is_a_righting_moment():
    v = nominal_vehicle()
    assert np.allclose(np.asarray(restoring_force(v, attitude(jnp.zeros(6)))), 0.0)
    g = np.asarray(restoring_force(v, attitude(jnp.asarray([0, 0, 0, 0.1, 0.2, 0.0]))))
    BGW = 0.02 * 200 * 9.81
    np.testing.assert_allclose(g[3:5], [BGW * math.cos(0.2) * math.sin(0.1), BGW * math.sin(0.2)])


def test_current_rate_is_the_time_derivative():
    """ν̇_c = d/dt ν_c(t, η(t)) along a motion with η̇ = J ν."""
    cur = paper_current(2.0)
    eta0 = jnp.asarray([0.0, 0.0, 0.0, 0.3, -0.4, 1.1])
    nu = jnp.asarray([0.2, -0.1, 0.05, 0.3, -0.2, 0.4])

    def nu_c_along(t):  # constant ν: η(t) ≈ η0 + t J ν to first order at t = 5
        eta = eta0 + (t - 5.0) * kinematics(eta0) @ nu
        return body_current(cur, t, eta, nu)[0]

    t = jnp.asarray(5.0)
    _, rate = jax.jvp(nu_c_along, (t,), (jnp.ones_like(t),))
    np.testing.assert_allclose(np.asarray(body_current(cur, t, eta0, nu)[1]), np.asarray(rate), atol=1e-12)


def test_rk4_is_fourth_order_on_the_open_loop_vehicle():
    truth = perturb(nominal_vehicle(), 0.2)
    B = thruster_matrix()
    u = jnp.asarray([40.0, -20.0, 30.0, 10.0, 25.0, -15.0, 5.0, 35.0])
    cur = paper_current(0.5)

    def f(t, x):
        eta, nu = x[:6], x[6:]
        nu_c, nu_c_dot = body_current(cur, t, eta, nu)
        tau = B @ (u * (1.0 + 0.3 * jnp.sin(t)))
        return jnp.concatenate([kinematics(eta) @ nu, acceleration(truth, attitude(eta), nu, tau, nu_c, nu_c_dot)]), None

    x0 = jnp.asarray([0, 0, 0, 0.2, 0.3, 0.1, 0.5, 0.1, -0.2, 0.1, 0.2, -0.1])

    def integrate(dt, n):
        def body(x, i):
            return rk4_step(f, i * dt, x, dt)[0], None
        return jax.lax.scan(body, x0, jnp.arange(n))[0]

    T = 4.0
    ref = integrate(T / 1600, 1600)
    errs = [float(jnp.max(jnp.abs(integrate(T / n, n) - ref))) for n in (25, 50, 100)]
    orders = [math.log2(errs[i] / errs[i + 1]) for i in range(2)]
    assert all(3.7 < p < 4.3 for p in orders), (errs, orders)


def test_coriolis_force_equals_matrix_product():
    from uasnn_jax.physics.vehicle import coriolis_force
    k1, k2 = jax.random.split(jax.random.PRNGKey(7))
    d, nu = jax.random.uniform(k1, (6,), minval=1.0, maxval=5.0), jax.random.normal(k2, (6,))
    np.testing.assert_allclose(np.asarray(coriolis_force(d, nu)), np.asarray(coriolis(jnp.diag(d), nu) @ nu),
                               atol=1e-12)
    # components first, batch last: column b of the batched result is the b-th single result
    D, NU = jax.random.uniform(k1, (6, 5), minval=1.0, maxval=5.0), jax.random.normal(k2, (6, 5))
    batched = np.asarray(coriolis_force(D, NU))
    for b in range(5):
        np.testing.assert_allclose(batched[:, b], np.asarray(coriolis(jnp.diag(D[:, b]), NU[:, b]) @ NU[:, b]),
                                   atol=1e-12)


@pytest.mark.parametrize("seed", range(4))
def test_closed_form_J_dot_nu_equals_autodiff(seed):
    """J̇ν of ``Attitude.J_dot_apply`` (closed form) against the jvp of J(η)ν along η̇ = J(η)ν."""
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    eta = jax.random.normal(k1, (6,)) * jnp.asarray([1, 1, 1, 1.0, 0.7, 2.0])
    nu = 2.0 * jax.random.normal(k2, (6,))
    eta_dot = kinematics_apply(eta, nu)
    by_jvp = jax.jvp(lambda et: kinematics_apply(et, nu), (eta,), (eta_dot,))[1]
    np.testing.assert_allclose(np.asarray(attitude(eta).J_dot_apply(nu)), np.asarray(by_jvp), rtol=1e-12, atol=1e-12)
