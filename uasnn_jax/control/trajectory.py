"""Desired trajectories (38), (39) as data.

η_d(t) = offset + velocity · t + radius · [sin ωt, cos ωt, 0, 0, 0, 0]:
  (38) straight: offset [1.5, 1.5, 1.5, 0, 0, 0], velocity [0.1, 0, −0.1, 0, 0, 0], radius 0;
  (39) spiral:   offset [0, 2, 0, 0, 0, 0], velocity [0, 0, −0.5144, 0, 0, 0], radius 2, ω 0.1.
η̇_d and η̈_d come from the same function by forward-mode autodiff, never hand-copied.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .._pytree import pytree_dataclass


@pytree_dataclass
class Trajectory:
    offset: jnp.ndarray  # (6,)
    velocity: jnp.ndarray  # (6,)
    radius: jnp.ndarray  # ()
    omega: jnp.ndarray  # ()


def _f(x, dtype):
    return jnp.asarray(x, dtype=dtype or jnp.result_type(float))


def straight_line(dtype=None) -> Trajectory:
    """(38): η_d1 = [1.5 + 0.1t, 1.5, 1.5 − 0.1t, 0, 0, 0]."""
    return Trajectory(_f([1.5, 1.5, 1.5, 0, 0, 0], dtype), _f([0.1, 0, -0.1, 0, 0, 0], dtype),
                      _f(0.0, dtype), _f(0.0, dtype))


def spiral(dtype=None) -> Trajectory:
    """(39): η_d2 = [2 sin 0.1t, 2 cos 0.1t + 2, −0.5144 t, 0, 0, 0]."""
    return Trajectory(_f([0, 2.0, 0, 0, 0, 0], dtype), _f([0, 0, -0.5144, 0, 0, 0], dtype),
                      _f(2.0, dtype), _f(0.1, dtype))


PAPER_TRAJECTORIES = {"straight": straight_line, "spiral": spiral}
TRAJECTORY_TYPES = tuple(PAPER_TRAJECTORIES)  # trajectory type codes 0, 1


def paper_trajectory(kind, dtype=None) -> Trajectory:
    """(38) or (39), by name or by type code (an index of ``TRAJECTORY_TYPES``; traceable, so
    ``vmap`` can mix trajectories in one batch)."""
    if isinstance(kind, str):
        return PAPER_TRAJECTORIES[kind](dtype)
    table = [make(dtype) for make in PAPER_TRAJECTORIES.values()]
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs)[kind], *table)


def desired_pose(traj: Trajectory, t):
    """η_d(t)."""
    wt = traj.omega * t
    circle = jnp.stack([jnp.sin(wt), jnp.cos(wt)])
    circle = jnp.concatenate([circle, jnp.zeros((4,) + circle.shape[1:], dtype=circle.dtype)])
    return traj.offset + traj.velocity * t + traj.radius * circle


def desired(traj: Trajectory, t):
    """(η_d, η̇_d, η̈_d) at time t, by nested jvp of ``desired_pose``."""
    pose = lambda tt: desired_pose(traj, tt)
    one = jnp.ones_like(t)

    def pose_and_rate(tt):
        return jax.jvp(pose, (tt,), (one,))

    (eta_d, eta_d_dot), (_, eta_d_ddot) = jax.jvp(pose_and_rate, (t,), (one,))
    return eta_d, eta_d_dot, eta_d_ddot
