"""Fault profiles against the paper's (35)–(37), written out here as printed."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from uasnn_jax.physics import abrupt_fault, fault_effectiveness, incipient_fault, intermittent_fault, no_fault
from uasnn_jax.physics.thrusters import FaultProfile


def k35(t):
    if t < 20:
        return 0.0
    if t < 60:
        return 0.5 / 40 * t - 0.5 / 2 + 0.1 * math.sin(math.pi / 5 * t - 4 * math.pi)
    return 0.5 + 0.1 * math.sin(math.pi / 10 * t - 6 * math.pi)


def k36(t):
    return 0.0 if t < 20 else 0.6 if t < 50 else 0.0 if t < 70 else 0.6


def k37(t):
    return 0.0 if t < 50 else 0.6


@pytest.mark.parametrize("profile,printed", [(incipient_fault, k35), (intermittent_fault, k36), (abrupt_fault, k37)])
def test_profiles_match_the_paper(profile, printed):
    ts = np.arange(0.0, 120.0, 0.05) + 0.001  # off the switching instants
    k = np.asarray(jax.vmap(lambda t: fault_effectiveness(profile(), t))(jnp.asarray(ts)))
    expected = np.clip([printed(t) for t in ts], 0.0, 1.0)
    np.testing.assert_allclose(k[:, 0], expected, atol=1e-12)
    np.testing.assert_allclose(k[:, 1:], 0.0)


def test_incipient_is_continuous_and_clipped():
    f = lambda t: float(fault_effectiveness(incipient_fault(), jnp.asarray(t))[0])
    for t in (20.0, 60.0):
        assert abs(f(t + 1e-7) - f(t - 1e-7)) < 1e-6
    # (35) as printed dips below 0 near t = 27 s: clipped to 0
    assert k35(27.0) < 0 and f(27.0) == 0.0
    ts = np.linspace(0, 100, 20001)
    k = np.asarray(jax.vmap(lambda t: fault_effectiveness(incipient_fault(), t))(jnp.asarray(ts)))[:, 0]
    assert np.max(np.abs(np.diff(k))) < 1e-3  # no jumps anywhere
    assert k.max() == pytest.approx(max(k35(t) for t in ts), abs=1e-9)


def test_fault_on_another_thruster_and_two_slots():
    k = np.asarray(fault_effectiveness(abrupt_fault(thruster=4), jnp.asarray(60.0)))
    np.testing.assert_allclose(k, [0, 0, 0, 0, 0.6, 0, 0, 0])
    two = jax.tree_util.tree_map(lambda a, b: jnp.stack([a[0], b[0]]), abrupt_fault(thruster=2),
                                 intermittent_fault(thruster=2))
    k = np.asarray(fault_effectiveness(two, jnp.asarray(80.0)))
    assert k[2] == pytest.approx(1 - 0.4 * 0.4)  # two slots on one thruster compose
    assert np.allclose(np.asarray(fault_effectiveness(no_fault(), jnp.asarray(80.0))), 0.0)


def test_profiles_batch_under_vmap():
    profiles = [incipient_fault(0), intermittent_fault(3), abrupt_fault(7), no_fault()]
    batched = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *profiles)
    t = jnp.asarray(55.0)
    got = np.asarray(jax.vmap(lambda p: fault_effectiveness(p, t))(batched))
    want = np.stack([np.asarray(fault_effectiveness(p, t)) for p in profiles])
    np.testing.assert_allclose(got, want)
    assert isinstance(batched, FaultProfile)
