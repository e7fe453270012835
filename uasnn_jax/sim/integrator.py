"""Classical fixed-step Runge–Kutta 4 over pytree states (docs/model.md §8)."""

from __future__ import annotations

import jax


def _axpy(x, a, k):
    """x + a k, leaf by leaf."""
    return jax.tree_util.tree_map(lambda xi, ki: xi + a * ki, x, k)


def rk4_step(f, t, x, dt):
    """One RK4 step of ẋ = f(t, x) for a pytree x; ``f`` returns (ẋ, aux) with ẋ shaped like x.
    Returns (x(t + dt), aux at (t, x))."""
    k1, aux = f(t, x)
    k2, _ = f(t + 0.5 * dt, _axpy(x, 0.5 * dt, k1))
    k3, _ = f(t + 0.5 * dt, _axpy(x, 0.5 * dt, k2))
    k4, _ = f(t + dt, _axpy(x, dt, k3))
    step = lambda xi, a, b, c, d: xi + (dt / 6.0) * (a + 2.0 * b + 2.0 * c + d)
    return jax.tree_util.tree_map(step, x, k1, k2, k3, k4), aux
