"""A rollout's metrics as numbers (SPEC §4, §7): ``metric_columns`` (vectorised numpy, any
batch shape flattened to rows) and ``summarize`` (plain Python floats/lists per rollout)."""

from __future__ import annotations

import math

import jax
import numpy as np

from .kinematics import AXES


def metric_columns(rollout):
    """{name: array}: one row per rollout (batch axes flattened), per-axis columns (rows, 6)."""
    m, st = jax.device_get((rollout.metrics, rollout.status))
    batch = np.shape(m.max_ratio)
    rows = int(np.prod(batch)) if batch else 1
    f = lambda x: np.reshape(np.asarray(x, dtype=float), (rows,) + np.shape(x)[len(batch):])
    b = lambda x: np.reshape(np.asarray(x, dtype=bool), (rows,) + np.shape(x)[len(batch):])
    dt = np.reshape(np.broadcast_to(np.asarray(rollout.dt, dtype=float), batch), (rows,))
    n, t_last = f(m.n_valid), f(m.t_last)
    alive, violated = b(st.alive), b(st.violated)
    last = f(m.last_unsettled)
    # settled: below tol from some time on, to the end of a rollout that ran its course
    settled = alive[:, None] & (last < t_last[:, None])
    obs_n = f(m.observer_n)
    with np.errstate(invalid="ignore", divide="ignore"):
        obs_axis = np.where(obs_n[:, None] > 0, np.sqrt(f(m.observer_sq) / obs_n[:, None]), np.nan)
        obs_rms = np.where(obs_n > 0, np.sqrt(f(m.observer_sq).sum(1) / (6 * obs_n)), np.nan)
        dist_rms = np.where(obs_n > 0, np.sqrt(f(m.disturbance_sq).sum(1) / (6 * obs_n)), np.nan)
        sat = np.where(n > 0, f(m.saturated_steps) / n, np.nan)
    return {
        "max_envelope_ratio": f(m.max_ratio),
        "violated": violated,
        "t_violation": np.where(violated, f(st.t_end), np.nan),
        "axes_out": b(st.axis_out),
        "singular": b(st.singular),
        "diverged": b(st.diverged),
        "t_end": np.where(np.isfinite(f(st.t_end)), f(st.t_end), np.nan),
        "valid_duration": n * dt,
        "settling_time": np.where(settled, last, np.nan),
        "final_abs_error": f(m.final_abs_error),
        "no_sign_change": f(m.min_signed_ratio) > 0,
        "saturation_fraction": sat,
        "observer_rms": obs_rms,
        "observer_rms_axis": obs_axis,
        "disturbance_rms": dist_rms,
        "kappa1_min": f(m.kappa1_min),
        "kappa2_min": f(m.kappa2_min),
        "kappa3": f(m.kappa3),
        "stiffness": f(m.stiffness),
        "za_norm_max": f(m.za_norm_max),
        "int_epsilon2": f(m.int_epsilon2),
        "int_e2": f(m.int_e2),
        "int_uc2": f(m.int_uc2),
        "int_du2": f(m.int_du2),
    }


def _py(x):
    """numpy → JSON-ready Python: NaN/inf → None."""
    if isinstance(x, np.ndarray):
        return [_py(v) for v in x]
    if isinstance(x, (np.bool_, bool)):
        return bool(x)
    x = float(x)
    return x if math.isfinite(x) else None


def summarize(rollout):
    """A dict of plain floats/lists (None for "never"/"undefined"); a list of dicts for a batch."""
    cols = metric_columns(rollout)
    rows = len(cols["max_envelope_ratio"])
    out = []
    for i in range(rows):
        d = {k: _py(v[i]) for k, v in cols.items() if k != "axes_out"}
        d["axes_out"] = [a for a, o in zip(AXES, cols["axes_out"][i]) if o]
        d["axes"] = list(AXES)
        out.append(d)
    return out[0] if np.ndim(rollout.metrics.max_ratio) == 0 else out
