"""Classical fixed-step Runge–Kutta 4 over pytree states (docs/model.md §8)."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def axpy(x, a, k):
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
    k2, _ = stage(t + 0.5 * dt, axpy(x, 0.5 * dt, k1), u_half)
    k3, _ = stage(t + 0.5 * dt, axpy(x, 0.5 * dt, k2), u_half)
    k4, _ = stage(t + dt, axpy(x, dt, k3), u1)
    step = lambda xi, a, b, c, d: xi + (dt / 6.0) * (a + 2.0 * b + 2.0 * c + d)
    return jax.tree_util.tree_map(step, x, k1, k2, k3, k4), aux


RK4_NODES = (0.0, 0.5, 0.5, 1.0)  # c_i: stage i is at t + c_i dt with state x + c_i dt k_{i−1}
RK4_WEIGHTS = (1.0, 2.0, 2.0, 1.0)  # 6 b_i


def rk4_tableau(dt):
    """``RK4_NODES`` and ``RK4_WEIGHTS`` as arrays of dt's dtype, for stage loops indexed by a traced i."""
    dtype = jnp.result_type(dt)
    return jnp.asarray(RK4_NODES, dtype), jnp.asarray(RK4_WEIGHTS, dtype)


def rk4_step_looped(f, t, x, dt):
    """``rk4_step`` (without inputs) with its four stages in a ``fori_loop`` over the tableau
    ``RK4_NODES``, ``RK4_WEIGHTS``, so that ``f`` appears once in the compiled program instead of
    four times: for rarely taken paths (the sub-steps of docs/model.md §8), whose compile time
    counts more than their run time. The same operations in the same order as ``rk4_step`` (stage 1
    adds 0·k and 1·k to zeros, which is exact). Returns x(t + dt)."""
    nodes, weights = rk4_tableau(dt)

    def stage(i, carry):
        k, acc = carry
        k, _ = f(t + nodes[i] * dt, axpy(x, nodes[i] * dt, k))
        return k, axpy(acc, weights[i], k)

    zero = jax.tree_util.tree_map(jnp.zeros_like, x)
    _, acc = jax.lax.fori_loop(0, 4, stage, (zero, zero))
    return jax.tree_util.tree_map(lambda xi, a: xi + (dt / 6.0) * a, x, acc)
