"""Controller: the auxiliary system's update, the allocation, the observer identity."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from uasnn_jax import paper_gains, paper_scenario, simulate
from uasnn_jax.physics import kinematics
from uasnn_jax.sim.closed_loop import LoopState, closed_loop_rhs, loop_constants
from uasnn_jax.control.controller import (ObserverState, apply_input_matrix, auxiliary_update, input_matrix,
                                         input_matrix_norm2)
from uasnn_jax.physics.kinematics import attitude
from uasnn_jax.physics.vehicle import mass_matrix


@pytest.mark.parametrize("seed", range(4))
def test_aux_update_never_grows_za(seed):
    """‖z_a‖ non-increasing under the linearly implicit update, λ_min(K₃) ≥ ½ (docs/model.md §5)."""
    key = jax.random.PRNGKey(seed)
    sigma, dt = 1e-3, 0.01
    K3 = 0.5 + jax.random.uniform(key, (6,))
    z_a = jnp.full((6,), 2 * sigma / jnp.sqrt(6.0))
    for i in range(300):
        k1, k2, key = jax.random.split(key, 3)
        H = jax.random.normal(k1, (6, 8)) * 0.05
        delta_u = jax.random.normal(k2, (8,)) * 10.0 ** jax.random.uniform(k2, (), minval=-2, maxval=3)
        new = auxiliary_update(z_a, H, delta_u, K3, sigma, dt, True, False)
        assert float(jnp.linalg.norm(new)) <= float(jnp.linalg.norm(z_a)) * (1 + 1e-12)
        z_a = new
    # the worst case c = ½ with K₃ = ½ exactly: still no growth
    H = jnp.eye(6, 8)
    z_a = jnp.full((6,), 0.01)
    du = jnp.zeros(8).at[0].set(1.0) * jnp.linalg.norm(z_a) / jnp.sqrt(6.0) * 1.0
    new = auxiliary_update(z_a, H, du, jnp.full((6,), 0.5), sigma, dt, True, False)
    assert float(jnp.linalg.norm(new)) <= float(jnp.linalg.norm(z_a))


def test_aux_frozen_below_sigma_and_off_switch():
    sigma = 1e-3
    z_a = jnp.full((6,), 0.3 * sigma)
    H = jnp.ones((6, 8))
    du = jnp.ones(8)
    assert np.allclose(np.asarray(auxiliary_update(z_a, H, du, jnp.full(6, 0.6), sigma, 0.01, True, False)), np.asarray(z_a))
    variant = auxiliary_update(z_a, H, du, jnp.full(6, 0.6), sigma, 0.01, True, True)
    np.testing.assert_allclose(np.asarray(variant), np.asarray(z_a - 0.01 * H @ du))
    off = auxiliary_update(jnp.zeros(6), H, du, jnp.full(6, 0.6), sigma, 0.01, False, False)
    assert np.all(np.isfinite(np.asarray(off))) and np.allclose(np.asarray(off), 0.0)


def test_allocation_inverts_H():
    """H = J M₀⁻¹ B₀ against dense matrices, and H H⁺ = I for the law's H⁺ = B₀⁺ M₀ J⁻¹."""
    sc = paper_scenario("straight", "none", current_amplitude=0.25, duration=1.0)
    const = loop_constants(sc)
    eta = sc.eta0
    dense = kinematics(eta) @ jnp.linalg.inv(mass_matrix(sc.nominal)) @ sc.B0
    np.testing.assert_allclose(np.asarray(input_matrix(sc.B0, const.m0, attitude(eta))), np.asarray(dense), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(const.B0_pinv), np.linalg.pinv(np.asarray(sc.B0)), atol=1e-12)
    for w in (jnp.arange(1.0, 7.0), jnp.asarray([0.3, -2.0, 1.0, 0.0, 5.0, -0.1])):
        u = const.B0_pinv @ (const.m0 * jnp.linalg.solve(kinematics(eta), w))
        np.testing.assert_allclose(np.asarray(apply_input_matrix(sc.B0, const.m0, attitude(eta), u)), np.asarray(w),
                                   atol=1e-9)


def test_input_matrix_norm_without_forming_H():
    """‖H‖²_F from the attitude and M₀⁻¹B₀ alone equals that of the dense J M₀⁻¹ B₀, at attitudes far from
    level (R's orthogonality is what removes it), one scenario and a batch-last batch."""
    sc = paper_scenario("straight", "none", current_amplitude=0.25, duration=1.0)
    m0 = loop_constants(sc).m0
    rng = np.random.default_rng(3)
    etas = np.concatenate([rng.normal(size=(5, 3)), rng.uniform(-1.4, 1.4, size=(5, 3))], axis=1)
    Minv_B0 = np.linalg.inv(np.asarray(mass_matrix(sc.nominal))) @ np.asarray(sc.B0)
    dense = [np.sum((np.asarray(kinematics(jnp.asarray(eta))) @ Minv_B0) ** 2) for eta in etas]
    for eta, want in zip(etas, dense):
        np.testing.assert_allclose(float(input_matrix_norm2(sc.B0, m0, attitude(jnp.asarray(eta)))), want, rtol=1e-13)
    B0_batch, m0_batch = jnp.asarray(sc.B0)[..., None] * jnp.ones(5), m0[:, None] * jnp.ones(5)
    batch = input_matrix_norm2(B0_batch, m0_batch, attitude(jnp.asarray(etas.T)))
    np.testing.assert_allclose(np.asarray(batch), dense, rtol=1e-13)


# the straight line's case is slow; the spiral's, which turns every attitude angle, stays in the default run
@pytest.mark.parametrize("trajectory,fault", [pytest.param("straight", "incipient", marks=pytest.mark.slow),
                                              ("spiral", "abrupt")])
def test_observer_identity_along_a_rollout(trajectory, fault):
    """D̂̇ = L (D − D̂) + P s, with D̂̇ the exact derivative along the closed-loop vector field."""
    sc = paper_scenario(trajectory, fault, current_amplitude=0.25, duration=60.0)
    gains = paper_gains()
    ro = simulate(sc, gains, save_every=100).trace
    const = loop_constants(sc)
    for k in (1, 10, 25, 55):
        t = ro.t[k]
        z_a = ro.law.z_a[k]
        nu = ro.nu[k]
        # the identity holds at every state: use the recorded (η, ν) with probe observer states
        z_D = jnp.linspace(-0.3, 0.4, 6)
        I_s = jnp.linspace(0.2, -0.1, 6)
        x = LoopState(ro.eta[k], nu, ObserverState(z_D, I_s))
        f = lambda tt, xx: closed_loop_rhs(tt, xx, z_a, sc, gains, const)
        x_dot, out = f(t, x)
        D_hat_of = lambda tt, xx: f(tt, xx)[1].law.D_hat
        _, D_hat_dot = jax.jvp(D_hat_of, (t, x), (jnp.ones_like(t), x_dot))
        L = gains.K1 * out.law.r
        expected = L * (out.D - out.law.D_hat) + gains.P * out.law.s
        np.testing.assert_allclose(np.asarray(D_hat_dot), np.asarray(expected), rtol=1e-7, atol=1e-7)
