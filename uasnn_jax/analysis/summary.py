"""``Summary``: the one host-side view of rollouts' metrics and status (numpy, batch first).

Every derived number of the project — success, settling, saturation share, observer error —
is a property here, computed once from ``Metrics``/``Status`` with the scan's own names.
Claims, Monte Carlo statistics, the tuning report and the CLI all read it; dicts appear only
when a row is written to JSON (``Summary.row``).
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from ..physics.kinematics import AXES
from ..sim.events import Status
from ..sim.metrics import Metrics

# derived per-rollout quantities written beside the metrics and status (``row``, ``columns``)
DERIVED = ("success", "settling_time", "settling_time_max", "no_sign_change", "saturation_fraction",
           "observer_rms", "observer_rms_axis", "disturbance_rms", "observer_relative", "valid_duration")


@dataclasses.dataclass(frozen=True)
class Summary:
    """Metrics and status of n rollouts, numpy arrays with the batch axis first ((n,) or (n, 6))."""

    metrics: Metrics
    status: Status
    dt: np.ndarray  # (n,)

    @classmethod
    def of(cls, rollout) -> "Summary":
        """From a Rollout of one scenario or of a batch (any leading batch axes are flattened)."""
        if not all(hasattr(rollout, name) for name in ("metrics", "status", "dt")):
            raise TypeError(f"Summary.of: expects a Rollout (simulate, simulate_batch, run_rollouts), got "
                            f"{type(rollout).__name__}")
        metrics, status, dt = jax.device_get((rollout.metrics, rollout.status, rollout.dt))
        batch = np.shape(metrics.max_ratio)
        rows = int(np.prod(batch)) if batch else 1
        flat = lambda x: np.reshape(np.asarray(x), (rows,) + np.shape(x)[len(batch):])
        return cls(metrics=jax.tree_util.tree_map(flat, metrics), status=jax.tree_util.tree_map(flat, status),
                   dt=np.reshape(np.broadcast_to(np.asarray(dt, dtype=float), batch), (rows,)))

    def __len__(self):
        return len(self.dt)

    def __getitem__(self, index) -> "Summary":
        """Rows by index, slice or boolean mask (always a Summary; ``row`` gives one as a dict)."""
        index = np.atleast_1d(np.arange(len(self))[index])
        pick = lambda x: np.asarray(x)[index]
        return Summary(jax.tree_util.tree_map(pick, self.metrics), jax.tree_util.tree_map(pick, self.status),
                       self.dt[index])

    @staticmethod
    def concatenate(parts) -> "Summary":
        cat = lambda *xs: np.concatenate(xs)
        return Summary(jax.tree_util.tree_map(cat, *[p.metrics for p in parts]),
                       jax.tree_util.tree_map(cat, *[p.status for p in parts]), np.concatenate([p.dt for p in parts]))

    # --- derived quantities ---------------------------------------------------------------
    @property
    def success(self) -> np.ndarray:
        """The rollout ran its course: valid inputs, the envelope kept, no singularity, no divergence."""
        st = self.status
        return ~(np.asarray(st.invalid) | np.asarray(st.violated) | np.asarray(st.singular) | np.asarray(st.diverged))

    @property
    def valid_duration(self) -> np.ndarray:
        return np.asarray(self.metrics.n_valid, dtype=float) * self.dt

    @property
    def settling_time(self) -> np.ndarray:
        """(n, 6): the last time |e_i| ≥ tol, where the error stayed below tol after it to the end
        of a rollout that ran its course; NaN otherwise (not settled, or the rollout ended early)."""
        m = self.metrics
        last = np.asarray(m.last_unsettled, dtype=float)
        settled = self.success[:, None] & (last < np.asarray(m.t_last, dtype=float)[:, None])
        return np.where(settled, last, np.nan)

    @property
    def settling_time_max(self) -> np.ndarray:
        """The worst axis's settling time (NaN if any axis did not settle)."""
        st = self.settling_time
        return np.where(np.isnan(st).any(axis=1), np.nan, np.max(np.nan_to_num(st, nan=-np.inf), axis=1))

    @property
    def no_sign_change(self) -> np.ndarray:
        """(n, 6): e_i never crossed zero (no overshoot) over the valid part."""
        return np.asarray(self.metrics.min_signed_ratio, dtype=float) > 0

    @property
    def saturation_fraction(self) -> np.ndarray:
        n = np.asarray(self.metrics.n_valid, dtype=float)
        return _ratio(np.asarray(self.metrics.saturated_steps, dtype=float), n)

    def _observer_sq(self) -> np.ndarray:
        """(n, 6) Σ (D − D̂)² of a law with an observer (TSPPC's ``observer_sq``); NaN for one without."""
        sq = getattr(self.metrics.law, "observer_sq", None)
        return np.full((len(self), 6), np.nan) if sq is None else np.asarray(sq, dtype=float)

    @property
    def observer_rms_axis(self) -> np.ndarray:
        """(n, 6): RMS of D − D̂ per axis over the valid steps after the observer window's start (NaN for a
        law without a disturbance estimate)."""
        n = np.asarray(self.metrics.observer_n, dtype=float)[:, None]
        return np.sqrt(_ratio(self._observer_sq(), n))

    @property
    def observer_rms(self) -> np.ndarray:
        n = 6 * np.asarray(self.metrics.observer_n, dtype=float)
        return np.sqrt(_ratio(self._observer_sq().sum(axis=1), n))

    @property
    def disturbance_rms(self) -> np.ndarray:
        n = 6 * np.asarray(self.metrics.observer_n, dtype=float)
        return np.sqrt(_ratio(np.asarray(self.metrics.disturbance_sq, dtype=float).sum(axis=1), n))

    @property
    def observer_relative(self) -> np.ndarray:
        """‖D − D̂‖_rms / ‖D‖_rms: the observer error relative to the disturbance's own scale."""
        return _ratio(self.observer_rms, self.disturbance_rms)

    # --- records --------------------------------------------------------------------------
    def columns(self) -> dict:
        """{name: array} of every metric (the controller's own, ``Metrics.law``, by their names), status
        field and derived quantity (for NPZ files)."""
        out = {f.name: np.asarray(getattr(self.metrics, f.name)) for f in dataclasses.fields(Metrics) if f.name != "law"}
        law = self.metrics.law
        if law is not None:
            out.update({f.name: np.asarray(getattr(law, f.name)) for f in dataclasses.fields(law)})
        out.update({f.name: np.asarray(getattr(self.status, f.name)) for f in dataclasses.fields(Status)})
        out.update({name: np.asarray(getattr(self, name)) for name in DERIVED})
        return out

    def row(self, i=0) -> dict:
        """Rollout ``i`` as a dict of Python numbers and lists (NaN/inf stay floats: the JSON
        writer turns them into null)."""
        d = {k: v[i].tolist() for k, v in self.columns().items()}
        d["axes_out"] = [a for a, out in zip(AXES, d.pop("axis_out")) if out]
        return d

    def rows(self) -> list:
        return [self.row(i) for i in range(len(self))]


def _ratio(num, den):
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)

