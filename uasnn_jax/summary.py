"""``summarize``: a rollout's metrics as plain Python numbers (SPEC §4, §7)."""

from __future__ import annotations

import math

import jax
import numpy as np

from .kinematics import AXES


def _float(x):
    x = float(x)
    return None if not math.isfinite(x) else x


def _one(m, st, dt):
    n = float(m.n_valid)
    t_last = float(m.t_last)
    # settled: below tol from some time on, to the end of a rollout that ran its course
    settled = [bool(st.alive) and float(m.last_unsettled[i]) < t_last for i in range(6)]
    last = [float(v) for v in m.last_unsettled]
    obs_n = float(m.observer_n)
    observer_axis = [math.sqrt(float(v) / obs_n) if obs_n > 0 else None for v in m.observer_sq]
    observer_rms = math.sqrt(float(np.sum(m.observer_sq)) / (6 * obs_n)) if obs_n > 0 else None
    disturbance_rms = math.sqrt(float(np.sum(m.disturbance_sq)) / (6 * obs_n)) if obs_n > 0 else None
    return {
        "max_envelope_ratio": _float(m.max_ratio),
        "violated": bool(st.violated),
        "t_violation": _float(st.t_end) if bool(st.violated) else None,
        "axes_out": [a for a, out in zip(AXES, st.axis_out) if bool(out)],
        "singular": bool(st.singular),
        "diverged": bool(st.diverged),
        "t_end": _float(st.t_end),
        "valid_duration": n * float(dt),
        # last time |e_i| ≥ tol; None where the error is still above tol at the end
        "settling_time": [last[i] if settled[i] else None for i in range(6)],
        "final_abs_error": [float(v) for v in m.final_abs_error],
        "no_sign_change": [bool(v > 0) for v in m.min_signed_ratio],
        "saturation_fraction": float(m.saturated_steps) / n if n else None,
        "observer_rms": observer_rms,
        "observer_rms_axis": observer_axis,
        "disturbance_rms": disturbance_rms,
        "kappa1_min": _float(m.kappa1_min),
        "kappa2_min": _float(m.kappa2_min),
        "kappa3": _float(m.kappa3),
        "stiffness": _float(m.stiffness),
        "za_norm_max": _float(m.za_norm_max),
        "int_epsilon2": _float(m.int_epsilon2),
        "int_e2": _float(m.int_e2),
        "int_uc2": _float(m.int_uc2),
        "int_du2": _float(m.int_du2),
        "axes": list(AXES),
    }


def summarize(rollout):
    """A dict of plain floats/lists (a list of dicts for a batched rollout)."""
    m, st = jax.device_get((rollout.metrics, rollout.status))
    dt = np.asarray(rollout.dt)
    if np.ndim(m.max_ratio) == 0:
        return _one(m, st, dt)
    flat = lambda tree: jax.tree_util.tree_map(lambda x: np.reshape(x, (-1,) + np.shape(x)[np.ndim(m.max_ratio):]), tree)
    m, st, dt = flat(m), flat(st), np.reshape(dt, -1)
    return [_one(jax.tree_util.tree_map(lambda x: x[i], m), jax.tree_util.tree_map(lambda x: x[i], st), dt[i])
            for i in range(len(dt))]
