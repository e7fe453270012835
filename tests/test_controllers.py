"""The controller interface: a law defined here flies through every entry point; the PID and
sliding-mode baselines against independent forms of their laws."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import uasnn_jax as u
from uasnn_jax import pytree_dataclass
from uasnn_jax.control.interface import Command, Controller, per_axis
from uasnn_jax.control.pid import PID, pid_gains
from uasnn_jax.control.sliding_mode import smc_gains
from uasnn_jax.physics.kinematics import attitude
from uasnn_jax.physics.linalg import matvec
from uasnn_jax.sim.closed_loop import LoopState, closed_loop_rhs, loop_constants


@pytree_dataclass
class NEDPD(Controller):
    """A PD law on the NED error, mapped through the nominal mass and the allocation (no state)."""

    Kp: jnp.ndarray
    Kd: jnp.ndarray

    def command(self, plant, ref, state, model):
        a_ned = -self.Kp * (plant.eta - ref.eta_d) - self.Kd * (plant.eta_dot - ref.eta_d_dot) + ref.eta_d_ddot
        return Command(u=matvec(model.B0_pinv, model.m0 * plant.att.J_inv_apply(a_ned)))


def _scenarios(n=4, duration=5.0):
    faults = ("abrupt", "incipient", "intermittent", "none")
    return [u.paper_scenario("straight", faults[j % 4], current_amplitude=0.1 + 0.05 * j, duration=duration,
                             initial_error=(0.3, -0.2, 0.1, 0.05, -0.05, 0.1)) for j in range(n)]


@pytest.mark.slow  # five programs compiled for a new law: ≈ 2 min on 2 cores; the PID and SMC tests cover the interface by default
def test_a_law_defined_here_flies_through_every_entry_point():
    """simulate, simulate_batch (shared and per-scenario gains), run_rollouts and jax.grad with respect
    to its gains; the batch equals the single rollouts, and the gradient equals central differences."""
    law = per_axis(NEDPD, Kp=1.0, Kd=2.0)
    scs = _scenarios()
    one = [u.simulate(sc, law, metrics_only=True).metrics.int_e2 for sc in scs]
    batch = u.stack_scenarios(scs)
    shared = u.simulate_batch(batch, law, metrics_only=True).metrics.int_e2
    per = u.simulate_batch(batch, jax.tree_util.tree_map(lambda g: jnp.stack([g] * 4), law), metrics_only=True)
    runner = u.run_rollouts(batch, law, chunk_size=2).metrics.int_e2
    np.testing.assert_allclose(np.asarray(shared), np.asarray(one), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(per.metrics.int_e2), np.asarray(one), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(runner), np.asarray(one), rtol=1e-12)
    assert np.all(u.Summary.of(per).success)
    assert "kappa1_min" not in u.Summary.of(per).row()  # the κ of (26) are TSPPC's

    def loss(kd):
        return jnp.sum(u.simulate_batch(batch, u.replace(law, Kd=kd), metrics_only=True).metrics.int_e2)

    kd = law.Kd
    grad = jax.grad(loss)(kd)
    h = 1e-5
    for i in (0, 5):
        step = jnp.zeros(6).at[i].set(h)
        fd = (loss(kd + step) - loss(kd - step)) / (2 * h)
        assert float(grad[i]) == pytest.approx(float(fd), rel=1e-5)
    assert float(grad[0]) != 0.0


def test_controller_parameters_are_checked_by_name():
    sc = _scenarios(1)[0]
    with pytest.raises(ValueError, match=r"gains.Kd.*> 0"):
        u.simulate(sc, per_axis(NEDPD, Kp=1.0, Kd=-1.0))
    with pytest.raises(ValueError, match=r"gains.k_aw.*≥ 0"):
        u.simulate(sc, pid_gains(k_aw=-0.5))
    u.simulate(sc, pid_gains(k_aw=0.0), metrics_only=True)  # k_aw may be 0: no anti-windup


def _stage(sc, law, x, held, t):
    const = loop_constants(sc)
    return closed_loop_rhs(t, x, held, sc, law, const)


def _rotation(phi, theta, psi):
    c, s = np.cos, np.sin
    Rz = np.array([[c(psi), -s(psi), 0], [s(psi), c(psi), 0], [0, 0, 1]])
    Ry = np.array([[c(theta), 0, s(theta)], [0, 1, 0], [-s(theta), 0, c(theta)]])
    Rx = np.array([[1, 0, 0], [0, c(phi), -s(phi)], [0, s(phi), c(phi)]])
    return Rz @ Ry @ Rx


def _euler_rate_matrix(phi, theta):
    c, s, t = np.cos, np.sin, np.tan
    return np.array([[1, s(phi) * t(theta), c(phi) * t(theta)], [0, c(phi), -s(phi)],
                     [0, s(phi) / c(theta), c(phi) / c(theta)]])


def test_pid_command_is_the_body_frame_law():
    """u = B₀⁺ M₀ (−K_p J⁻¹e − K_d (ν − J⁻¹η̇_d) − K_i ξ) without feed-forward, J built here in numpy."""
    sc = u.paper_scenario("spiral", "none", duration=1.0)
    law = pid_gains(Kp=[1.0, 2, 3, 4, 5, 6], Ki=0.3, Kd=1.5, feedforward=False)
    rng = np.random.default_rng(0)
    eta = np.asarray(sc.eta0) + rng.normal(0, 0.1, 6)
    nu, xi = rng.normal(0, 0.2, 6), rng.normal(0, 0.3, 6)
    t = jnp.asarray(0.7)
    _, out = _stage(sc, law, LoopState(jnp.asarray(eta), jnp.asarray(nu), jnp.asarray(xi)), None, t)
    eta_d, eta_d_dot, _ = (np.asarray(v) for v in u.control.desired(sc.trajectory, t))
    R, T = _rotation(*eta[3:]), _euler_rate_matrix(eta[3], eta[4])
    J_inv = np.block([[R.T, np.zeros((3, 3))], [np.zeros((3, 3)), np.linalg.inv(T)]])
    a = -np.asarray(law.Kp) * (J_inv @ (eta - eta_d)) - 1.5 * (nu - J_inv @ eta_d_dot) - 0.3 * xi
    B0 = np.asarray(sc.B0)
    m0 = np.asarray(loop_constants(sc).m0)
    expected = B0.T @ np.linalg.solve(B0 @ B0.T, m0 * a)
    np.testing.assert_allclose(np.asarray(out.u), expected, rtol=1e-10, atol=1e-10)


def test_pid_anti_windup_moves_the_integral_with_the_saturation():
    """ξ̇ = e_b exactly while no thruster saturates; otherwise the integral term −K_i ξ moves towards
    the acceleration the thrusters deliver, at k_aw times the gap (Åström & Hägglund's back-calculation):
    −K_i (ξ̇ − e_b) = k_aw M₀⁻¹ B₀ (u_c − u)."""
    sc = u.paper_scenario("straight", "none", duration=1.0)
    law = pid_gains(Kp=50.0, Ki=2.0, k_aw=0.7)
    const = loop_constants(sc)
    eta_d0 = u.control.trajectory.desired_pose(sc.trajectory, jnp.asarray(0.0))
    for scale in (0.001, 3.0):
        eta = eta_d0 + scale * (sc.eta0 - eta_d0)
        x = LoopState(eta, jnp.zeros(6), jnp.zeros(6))
        x_dot, out = closed_loop_rhs(jnp.asarray(0.0), x, None, sc, law, const)
        excess = np.asarray(sc.B0) @ (np.asarray(out.u_c) - np.asarray(out.u)) / np.asarray(const.m0)
        integral_rate = -2.0 * (np.asarray(x_dot.law) - np.asarray(out.law.e_body))  # d/dt of −K_i ξ beyond e_b
        np.testing.assert_allclose(integral_rate, 0.7 * excess, atol=1e-10)
        assert (np.abs(excess).max() > 1.0) == (scale == 3.0)


def test_sliding_variable_obeys_the_reaching_law():
    """Along the closed loop, ṡ = −K_d s − K sat(s/φ) + D (D: the lumped uncertainty (20) leaves), the
    derivative by forward-mode autodiff of s along the vector field, at unsaturated states."""
    sc = u.paper_scenario("spiral", "abrupt", duration=1.0, current_amplitude=0.2)
    law = smc_gains(Lambda=[0.4, 0.5, 0.6, 0.7, 0.8, 0.9], Kd=0.8, K=0.3, phi=0.05)
    const = loop_constants(sc)
    rng = np.random.default_rng(1)
    checked = 0
    for k in range(6):
        t = jnp.asarray(0.1 + 0.13 * k)
        eta_d, eta_d_dot, _ = u.control.desired(sc.trajectory, t)
        eta = eta_d + jnp.asarray(rng.normal(0, 0.02, 6))
        nu = attitude(eta).J_inv_apply(eta_d_dot) + jnp.asarray(rng.normal(0, 0.01, 6))  # near the reference
        x = LoopState(eta, nu)
        f = lambda tt, xx: closed_loop_rhs(tt, xx, None, sc, law, const)
        x_dot, out = f(t, x)
        if not np.allclose(np.asarray(out.u), np.asarray(out.u_c)):
            continue
        _, s_dot = jax.jvp(lambda tt, xx: f(tt, xx)[1].law.s, (t, x), (jnp.ones_like(t), x_dot))
        s = np.asarray(out.law.s)
        expected = -0.8 * s - 0.3 * np.clip(s / 0.05, -1, 1) + np.asarray(out.D)
        np.testing.assert_allclose(np.asarray(s_dot), expected, rtol=1e-8, atol=1e-8)
        checked += 1
    assert checked >= 3


def test_the_baselines_have_their_own_stiffness_estimate_and_no_tsppc_metrics():
    sc = _scenarios(1)[0]
    r = u.simulate(sc, smc_gains(Kd=1.0, K=0.2, phi=0.1, Lambda=0.5), metrics_only=True)
    assert float(r.metrics.stiffness) == pytest.approx(0.01 * (1.0 + 0.2 / 0.1))  # max(K_d + K/φ, Λ)
    assert r.metrics.law is None
    row = u.Summary.of(r).row()
    assert np.isnan(row["observer_relative"]) and "kappa1_min" not in row
    assert isinstance(pid_gains(), PID)


def test_a_gains_file_records_its_law(tmp_path):
    import json

    from uasnn_jax.output.records import load_gains, save_gains

    path = tmp_path / "pid.json"
    save_gains(path, pid_gains(Kp=[1.0, 2, 3, 4, 5, 6], feedforward=False), None, method="test")
    loaded, record = load_gains(path)
    assert isinstance(loaded, PID) and loaded.feedforward is False and record["controller"] == "pid"
    np.testing.assert_array_equal(np.asarray(loaded.Kp), [1.0, 2, 3, 4, 5, 6])
    data = json.loads(path.read_text())
    for change, message in (({"controller": "lqr"}, r"controller must be one of \['pid', 'smc', 'tsppc'\]"),
                            ({"options": {"feedforward": 1}}, r"options.feedforward must be a bool"),
                            ({"options": {"gain": True}}, r"options must be an object of \['feedforward'\]"),
                            ({"gains": {**data["gains"], "lam": 1.0}}, r"unknown gains \['lam'\]")):
        path.write_text(json.dumps({**data, **change}))
        with pytest.raises(ValueError, match=message):
            load_gains(path)


@pytest.mark.slow
def test_montecarlo_flies_the_baselines_beside_tsppc(tmp_path):
    """`uasnn montecarlo --controller tsppc,pid,smc --gains PID_FILE`: four flights on the same draws,
    every pair compared, the file's flight labelled by its law."""
    import json

    from uasnn_jax.cli import main
    from uasnn_jax.output.records import save_gains

    gains = tmp_path / "tuned_gains.json"
    save_gains(gains, pid_gains(Kp=2.0, Kd=3.0))
    out = tmp_path / "mc"
    assert main(["montecarlo", "--n", "4", "--chunk", "2", "--duration", "2", "--resolve", "1",
                 "--controller", "tsppc,pid,smc", "--gains", str(gains), "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert list(s["flights"]) == ["tsppc", "pid", "smc", "pid@tuned_gains"]
    assert "tsppc vs pid@tuned_gains" in s["paired"] and s["flights"]["pid"]["n"] == 4
    config = json.loads((out / "config.json").read_text())
    assert [f["law"] for f in config["flights"]] == ["tsppc", "pid", "smc", "pid"]
    assert "| pid@tuned_gains |" in (out / "report.md").read_text()
    with pytest.raises(SystemExit):  # argparse: exit code 2 with one line naming --controller
        main(["montecarlo", "--controller", "tsppc,lqr", "--out", str(tmp_path / "x")])
