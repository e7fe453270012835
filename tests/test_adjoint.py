"""The step (``sim.stepping.rk4_substepped``) and its hand-written adjoint (``sim.adjoint``) against
the same step written plainly, RK4 sub-steps in a Python loop per scenario, and JAX's reverse mode of
it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from uasnn_jax.sim.adjoint import rk4_step_adjoint
from uasnn_jax.sim.integrator import rk4_step
from uasnn_jax.sim.stepping import BLOCK, rk4_substepped

# per scenario: one step, part of a block of sub-steps, two blocks, a block and a half
COUNTS = np.array([1, 4, 2 * BLOCK, 1, BLOCK + 4])


def field(t, x, sig, p):
    """A small nonlinear, time-varying vector field with signals, parameters and an aux output."""
    a, b = x
    da = jnp.sin(p["w"] * a) * b + sig["s"] * t + p["c"] * sig["c"]
    db = -p["w"] * a * b**2 + sig["s"] ** 2 - p["c"] * b
    return (da, db), {"r": a * b + p["c"], "q": jnp.tanh(b) * sig["c"]}


def signals(t, p):
    return {"s": jnp.sin(p["c"] * t + 0.3), "c": jnp.cos(2.0 * t) * jnp.exp(-0.1 * t)}


def count_of(aux, p):
    return p["n"]


def plain_one(n):
    """One scenario's step with JAX's own reverse mode: n RK4 steps of dt/n, the table's signals where
    n = 1 and ``signals`` at the stage times otherwise; aux from the first stage on the table's first
    row (the stage that sets n)."""
    def step(t, x, dt, table, p):
        _, aux0 = field(t, x, table[0], p)
        if n == 1:
            x, _ = rk4_step(lambda tt, xx, sg: field(tt, xx, sg, p), t, x, dt, table)
            return x, aux0
        h = dt / n
        for j in range(n):
            sigs = tuple(signals(t + j * h + c * h, p) for c in (0.0, 0.5, 1.0))
            x, _ = rk4_step(lambda tt, xx, sg: field(tt, xx, sg, p), t + j * h, x, h, sigs)
        return x, aux0
    return step


def plain_step(t, x, dt, table, p):
    """The same step with JAX's own reverse mode, scenario by scenario (``plain_one``)."""
    outs, auxes = [], []
    for s, n in enumerate(COUNTS):  # (each scenario keeps a trailing batch axis of 1)
        col = lambda tree: jax.tree_util.tree_map(lambda v: v[..., s:s + 1] if jnp.ndim(v) and v.shape[-1] == len(COUNTS) else v, tree)
        xs, aux0 = plain_one(int(n))(col(t), col(x), col(dt), col(table), col(p))
        outs.append(xs)
        auxes.append(aux0)
    stack = lambda trees: jax.tree_util.tree_map(lambda *v: jnp.concatenate(v, axis=-1), *trees)
    return stack(outs), stack(auxes)


def inputs():
    B = len(COUNTS)
    rng = np.random.default_rng(0)
    x = (jnp.asarray(rng.normal(size=(2, B))), jnp.asarray(0.5 * rng.normal(size=(2, B))))
    dt = jnp.asarray(rng.uniform(0.05, 0.2, B))
    t = 3.0 * dt
    p = {"w": jnp.asarray([[1.3], [0.7]]), "c": jnp.asarray(rng.uniform(0.2, 0.5, B)), "n": jnp.asarray(COUNTS, jnp.int32)}
    table = tuple(signals(t + c * dt, p) for c in (0.0, 0.5, 1.0))
    return t, x, dt, table, p


def loss(step, t, x, dt, table, p):
    x_new, aux = step(t, x, dt, table, p)
    leaves = jax.tree_util.tree_leaves((x_new, aux))
    return sum(jnp.sum(jnp.cos(v) * (k + 1)) for k, v in enumerate(leaves))


def adjoint_step(t, x, dt, table, p):
    return rk4_step_adjoint(field, signals, count_of, t, x, dt, table, p)


def forward_step(t, x, dt, table, p):
    return rk4_substepped(field, signals, count_of, t, x, dt, table, p)


def test_forward_pass_is_the_plain_step():
    """The forward step and the adjoint's forward pass (one implementation of the sub-steps, compiled in
    two programs) both equal the plain step to round-off."""
    args = inputs()
    want = jax.tree_util.tree_leaves(plain_step(*args))
    forward = jax.tree_util.tree_leaves(forward_step(*args))
    for a, b, c in zip(jax.tree_util.tree_leaves(adjoint_step(*args)), want, forward):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-14, atol=1e-15)
        np.testing.assert_allclose(np.asarray(c), np.asarray(b), rtol=1e-14, atol=1e-15)


def test_forward_step_gradient_equals_jax_reverse_mode_of_the_plain_step():
    """JAX differentiates the forward step (``adjoint="autodiff"``) through its fixed-trip loops."""
    args = inputs()
    want = jax.grad(lambda *a: loss(plain_step, *a), argnums=(1, 4), allow_int=True)(*args)
    got = jax.grad(lambda *a: loss(forward_step, *a), argnums=(1, 4), allow_int=True)(*args)
    for a, b in zip(jax.tree_util.tree_leaves(want), jax.tree_util.tree_leaves(got)):
        if a.dtype == jax.dtypes.float0:
            continue
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-11, atol=1e-13 * float(np.max(np.abs(a))))


def _gradients_agree(argnum_sets):
    args = inputs()
    for argnums in argnum_sets:
        want = jax.grad(lambda *a: loss(plain_step, *a), argnums=argnums, allow_int=True)(*args)
        got = jax.grad(lambda *a: loss(adjoint_step, *a), argnums=argnums, allow_int=True)(*args)
        for a, b in zip(jax.tree_util.tree_leaves(want), jax.tree_util.tree_leaves(got)):
            if a.dtype == jax.dtypes.float0:
                continue
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-11, atol=1e-13 * float(np.max(np.abs(a))))
            assert np.any(np.asarray(a) != 0)


def test_gradient_equals_jax_reverse_mode_of_the_plain_step():
    """Every input at once (time, state, step, table, parameters)."""
    _gradients_agree([(0, 1, 2, 3, 4)])


@pytest.mark.slow
def test_gradient_of_each_input_alone_equals_jax_reverse_mode():
    """Each input alone: the backward pass differentiates only the inputs that carry a tangent, so each
    subset is its own program."""
    _gradients_agree([(1,), (2,), (3,), (4,)])


def test_one_scenario_without_a_batch_axis():
    """One scenario (shapes without a batch axis: the sub-steps run under a cond, not in gathered
    rounds) at n = 1, 4 and 16: the gradient with respect to every input equals JAX's reverse mode
    of the plain step."""
    args = inputs()
    B = len(COUNTS)
    for s in range(3):
        one = jax.tree_util.tree_map(lambda v: v[..., s] if v.shape[-1] == B else v[..., 0], args)
        want = jax.grad(lambda *a: loss(plain_one(int(COUNTS[s])), *a), argnums=(0, 1, 2, 3, 4), allow_int=True)(*one)
        got = jax.grad(lambda *a: loss(adjoint_step, *a), argnums=(0, 1, 2, 3, 4), allow_int=True)(*one)
        for a, b in zip(jax.tree_util.tree_leaves(want), jax.tree_util.tree_leaves(got)):
            if a.dtype == jax.dtypes.float0:
                continue
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-11, atol=1e-13 * float(np.max(np.abs(a))))
