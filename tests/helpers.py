"""Helpers shared by the tests: tree comparison and the standard short scenarios.

Rollouts compile once per (horizon, options, batch shape): the tests use the horizons below so
that most of them reuse a compiled rollout instead of compiling their own.
"""

import jax
import numpy as np

import uasnn_jax as u

SHORT = 20.0  # s: the horizon of most tests (2000 steps; the literal current fails at 17.85 s)
GAINS = u.paper_gains()


def short_scenario(trajectory="straight", fault="abrupt", duration=SHORT, **kw):
    """A paper scenario on the shared short horizon (feasible current unless given)."""
    return u.paper_scenario(trajectory, fault, duration=duration, **kw)


def assert_trees_close(a, b, rtol=1e-12, atol=0.0, equal_nan=False):
    """Every leaf of two pytrees of the same structure close; the failing leaf is named."""
    la, ta = jax.tree_util.tree_flatten_with_path(a)
    lb, tb = jax.tree_util.tree_flatten_with_path(b)
    assert ta == tb, (ta, tb)
    for (path, x), (_, y) in zip(la, lb):
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape, (jax.tree_util.keystr(path), x.shape, y.shape)
        if x.dtype == bool:
            np.testing.assert_array_equal(x, y, err_msg=jax.tree_util.keystr(path))
        else:
            np.testing.assert_allclose(x, y, rtol=rtol, atol=atol, equal_nan=equal_nan,
                                       err_msg=jax.tree_util.keystr(path))


def tiny_tuning():
    """The tuning program the tests, notebook 03 and the gradient checks share: (config, compiled
    value-and-gradient of the objective). Batch 3 on the short horizon, remat every 10 steps."""
    from tuning import TuneConfig
    from tuning.objective import ObjectiveWeights
    from tuning.params import Margins
    from tuning.train import gradient_fn

    cfg = TuneConfig(iterations=4, batch=3, duration=SHORT, checkpoint_every=10, save_every=2, learning_rate=0.05,
                     fixed_batch=True)
    return cfg, gradient_fn(cfg, ObjectiveWeights(), Margins())
