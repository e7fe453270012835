"""Classical fixed-step Runge–Kutta 4 over pytree states (docs/model.md §8)."""

from __future__ import annotations

import jax


def _axpy(x, a, k):
    """x + a k, leaf by leaf."""
    return jax.tree_util.tree_map(lambda xi, ki: xi + a * ki, x, k)


def rk4_step(f, t, x, dt, inputs=None):
    """One RK4 step of ẋ = f(t, x) for a pytree x; ``f`` returns (ẋ, aux) with ẋ shaped like x.
    With ``inputs`` = (u(t), u(t + dt/2), u(t + dt)), time-only inputs evaluated beforehand,
    ``f(t, x, u)`` is called instead. Returns (x(t + dt), aux at (t, x))."""
    if inputs is not None:
        u0, u_half, u1 = inputs
        stage = lambda tt, xx, uu: f(tt, xx, uu)
    else:
        u0 = u_half = u1 = None
        stage = lambda tt, xx, uu: f(tt, xx)
    k1, aux = stage(t, x, u0)
    k2, _ = stage(t + 0.5 * dt, _axpy(x, 0.5 * dt, k1), u_half)
    k3, _ = stage(t + 0.5 * dt, _axpy(x, 0.5 * dt, k2), u_half)
    k4, _ = stage(t + dt, _axpy(x, dt, k3), u1)
    step = lambda xi, a, b, c, d: xi + (dt / 6.0) * (a + 2.0 * b + 2.0 * c + d)
    return jax.tree_util.tree_map(step, x, k1, k2, k3, k4), aux
