"""Monte Carlo over faults, model error, current, initial error and trajectory (issue 4).

``sample_scenarios(key, n, spec)`` draws a batched Scenario with no Python loop over n;
``run(scenarios, gains)`` rolls it out in fixed-size chunks (metrics only, memory flat in
n), each chunk split across ``jax.devices()`` with a NamedSharding over a 1-D mesh.
TSPPC and PPC (or two gain sets) see the same draws: common random numbers.
"""

from __future__ import annotations

import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .current import OceanCurrent
from .envelope import paper_envelope
from .rollout import simulate_batch
from .scenario import DT, PAPER_NU0, Scenario
from .summary import metric_columns
from .thrusters import N_FAULT_SLOTS, N_THRUSTERS, FaultProfile, thruster_matrix
from .trajectory import desired_pose, spiral, straight_line
from .validation import check_gains, check_scenario
from .vehicle import nominal_vehicle, perturb

FAULT_TYPES = ("none", "incipient", "intermittent", "abrupt")
TRAJECTORY_TYPES = ("straight", "spiral")


@dataclasses.dataclass(frozen=True)
class SamplerSpec:
    """Ranges of the sampled quantities (uniform on each interval unless said)."""

    fault_types: tuple = FAULT_TYPES  # drawn with equal probability
    second_fault_probability: float = 0.25  # a second, different faulty thruster
    onset: tuple = (5.0, 80.0)  # s
    severity: tuple = (0.1, 1.0)  # k reached, up to total loss
    ramp: tuple = (5.0, 40.0)  # s, incipient only
    ripple: tuple = (0.0, 0.1)  # incipient ripple amplitude
    on_time: tuple = (5.0, 30.0)  # s, intermittent
    off_time: tuple = (5.0, 30.0)  # s, intermittent
    model_error: float = 0.2  # Δ per coefficient in ±model_error
    current_amplitude: tuple = (0.0, 1.0)  # m/s (the thrust budget holds A ≲ 0.95 at 60 N)
    current_period: tuple = (30.0, 120.0)  # s
    current_phase: tuple = (-math.pi, math.pi)
    current_heading: tuple = (-math.pi, math.pi)
    initial_error: tuple = (0.3, 0.95)  # |e_i(0)| / ρ₀, random sign per axis
    max_initial_pitch: float = 1.5  # rad: |θ(0)| capped (the paper's start), clear of π/2
    trajectories: tuple = TRAJECTORY_TYPES
    u_max: float = 60.0
    envelope: str = "table3"
    duration: float = 100.0
    dt: float = DT

    def __post_init__(self):
        for name in ("onset", "severity", "ramp", "ripple", "on_time", "off_time", "current_amplitude",
                     "current_period", "current_phase", "current_heading", "initial_error"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise ValueError(f"SamplerSpec.{name}: need finite lo ≤ hi, got {(lo, hi)}")
        if not 0 <= self.severity[0] <= self.severity[1] <= 1:
            raise ValueError(f"SamplerSpec.severity: must lie in [0, 1], got {self.severity}")
        if not 0 < self.initial_error[0] <= self.initial_error[1] < 1:
            raise ValueError(f"SamplerSpec.initial_error: must lie in (0, 1), got {self.initial_error}")
        if self.current_amplitude[0] < 0 or self.current_period[0] <= 0:
            raise ValueError("SamplerSpec.current_amplitude must be ≥ 0 and current_period > 0")
        if not 0 <= self.second_fault_probability <= 1 or not 0 <= self.model_error < 1:
            raise ValueError("SamplerSpec: second_fault_probability in [0, 1], model_error in [0, 1)")
        unknown = set(self.fault_types) - set(FAULT_TYPES) or set(self.trajectories) - set(TRAJECTORY_TYPES)
        if unknown or not self.fault_types or not self.trajectories:
            raise ValueError(f"SamplerSpec: unknown or empty fault_types/trajectories {sorted(unknown)}")
        if self.u_max <= 0 or self.dt <= 0 or self.duration < self.dt:
            raise ValueError("SamplerSpec: u_max > 0, dt > 0 and duration ≥ dt are required")


def _uniform(key, n, bounds, dtype):
    return jax.random.uniform(key, (n,), dtype, minval=bounds[0], maxval=bounds[1])


def _fault_slot(key, n, spec, dtype):
    """Parameters of one fault slot for n scenarios; returns (fields, type index)."""
    ks = jax.random.split(key, 8)
    allowed = jnp.asarray([FAULT_TYPES.index(f) for f in spec.fault_types])
    kind = allowed[jax.random.randint(ks[0], (n,), 0, len(allowed))]
    is_ = lambda name: kind == FAULT_TYPES.index(name)
    zero = jnp.zeros((n,), dtype)
    fields = dict(
        thruster=jax.random.randint(ks[1], (n,), 0, N_THRUSTERS),
        onset=_uniform(ks[2], n, spec.onset, dtype),
        severity=jnp.where(is_("none"), zero, _uniform(ks[3], n, spec.severity, dtype)),
        ramp=jnp.where(is_("incipient"), _uniform(ks[4], n, spec.ramp, dtype), zero),
        amplitude=jnp.where(is_("incipient"), _uniform(ks[5], n, spec.ripple, dtype), zero),
        omega_ramp=jnp.full((n,), math.pi / 5, dtype),  # (35)'s ripple frequencies
        omega_hold=jnp.full((n,), math.pi / 10, dtype),
        on_time=jnp.where(is_("intermittent"), _uniform(ks[6], n, spec.on_time, dtype), 1.0),
        off_time=jnp.where(is_("intermittent"), _uniform(ks[7], n, spec.off_time, dtype), zero),
        permanent_after=jnp.full((n,), jnp.inf, dtype),
    )
    return fields, kind


def sample_scenarios(key, n, spec: SamplerSpec = SamplerSpec(), controller="tsppc", dtype=None):
    """n scenarios (a batched Scenario) and the sampled parameters (a dict of (n, …) arrays).

    The same key gives the same draws for every ``controller`` (common random numbers).
    """
    if controller not in ("tsppc", "ppc"):
        raise ValueError(f"controller: unknown value {controller!r}; choose 'tsppc' or 'ppc'")
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"n: must be a positive integer, got {n!r}")
    dtype = dtype or jnp.result_type(float)
    k_fault1, k_fault2, k_second, k_model, k_cur, k_e0, k_sign, k_traj = jax.random.split(key, 8)

    slot1, kind1 = _fault_slot(k_fault1, n, spec, dtype)
    slot2, kind2 = _fault_slot(k_fault2, n, spec, dtype)
    second = jax.random.uniform(k_second, (n,)) < spec.second_fault_probability
    # the second fault sits on a different thruster
    slot2["thruster"] = (slot1["thruster"] + 1 + slot2["thruster"] % (N_THRUSTERS - 1)) % N_THRUSTERS
    slot2["severity"] = jnp.where(second, slot2["severity"], 0.0)
    kind2 = jnp.where(second, kind2, FAULT_TYPES.index("none"))
    fault = FaultProfile(**{name: jnp.stack([slot1[name], slot2[name]], axis=1) for name in slot1})
    assert N_FAULT_SLOTS == 2

    nominal = nominal_vehicle(dtype)
    leaves, treedef = jax.tree_util.tree_flatten(nominal)
    keys = jax.random.split(k_model, len(leaves))
    delta = jax.tree_util.tree_unflatten(treedef, [
        jax.random.uniform(k, (n,) + np.shape(x), dtype, -spec.model_error, spec.model_error)
        for k, x in zip(keys, leaves)])
    truth = jax.vmap(perturb, in_axes=(None, 0))(nominal, delta)

    kc = jax.random.split(k_cur, 4)
    current = OceanCurrent(
        amplitude=_uniform(kc[0], n, spec.current_amplitude, dtype),
        omega=2 * math.pi / _uniform(kc[1], n, spec.current_period, dtype),
        phase=_uniform(kc[2], n, spec.current_phase, dtype),
        heading=_uniform(kc[3], n, spec.current_heading, dtype),
    )

    allowed = jnp.asarray([TRAJECTORY_TYPES.index(t) for t in spec.trajectories])
    traj_kind = allowed[jax.random.randint(k_traj, (n,), 0, len(allowed))]
    lines, spirals = straight_line(dtype), spiral(dtype)
    trajectory = jax.tree_util.tree_map(
        lambda a, b: jnp.where((traj_kind == 1).reshape((n,) + (1,) * np.ndim(a)), b, a), lines, spirals)

    env = paper_envelope(spec.envelope, finite_time=controller == "tsppc", dtype=dtype)
    fraction = jax.random.uniform(k_e0, (n, 6), dtype, spec.initial_error[0], spec.initial_error[1])
    sign = jnp.where(jax.random.bernoulli(k_sign, 0.5, (n, 6)), 1.0, -1.0).astype(dtype)
    magnitude = fraction * env.rho0
    magnitude = magnitude.at[:, 4].set(jnp.minimum(magnitude[:, 4], spec.max_initial_pitch))
    e0 = sign * magnitude
    eta0 = jax.vmap(lambda tr: desired_pose(tr, jnp.zeros((), dtype)))(trajectory) + e0

    bcast = lambda x: jnp.broadcast_to(x, (n,) + np.shape(x))
    f = lambda x: jnp.full((n,), x, dtype)
    scenarios = Scenario(
        truth=truth, nominal=jax.tree_util.tree_map(bcast, nominal),
        B0=bcast(thruster_matrix(dtype=dtype)), u_max=jnp.full((n, N_THRUSTERS), spec.u_max, dtype),
        trajectory=trajectory, envelope=jax.tree_util.tree_map(bcast, env), current=current, fault=fault,
        eta0=eta0, nu0=bcast(jnp.asarray(PAPER_NU0, dtype)), sigma=f(1e-3),
        aux_enabled=f(1.0 if controller == "tsppc" else 0.0), aux_variant=f(0.0), dt=f(spec.dt),
        n_steps=int(round(spec.duration / spec.dt)),
    )
    params = {
        "fault_type": kind1, "fault_thruster": slot1["thruster"], "fault_onset": slot1["onset"],
        "fault_severity": slot1["severity"], "fault_ramp": slot1["ramp"], "fault_on_time": slot1["on_time"],
        "fault_off_time": slot1["off_time"], "second_fault_type": kind2,
        "second_fault_thruster": jnp.where(second, slot2["thruster"], -1),
        "second_fault_severity": slot2["severity"], "second_fault_onset": slot2["onset"],
        "current_amplitude": current.amplitude, "current_period": 2 * math.pi / current.omega,
        "current_phase": current.phase, "current_heading": current.heading,
        "trajectory": traj_kind, "initial_error": e0,
        "model_error_mass": delta.mass, "model_error_damping_linear": delta.damping_linear,
        "model_error_damping_quadratic": delta.damping_quadratic, "model_error_added_mass": delta.added_mass,
    }
    return scenarios, params


def take(tree, start, stop):
    """Rows [start, stop) of a batched pytree."""
    return jax.tree_util.tree_map(lambda x: x[start:stop], tree)


def _pad(tree, size):
    """Pad the leading axis to ``size`` by repeating the last row (shapes stay fixed)."""
    def pad(x):
        extra = size - x.shape[0]
        return x if extra == 0 else jnp.concatenate([x, jnp.repeat(x[-1:], extra, axis=0)])
    return jax.tree_util.tree_map(pad, tree)


def batch_sharding(devices=None):
    """NamedSharding of the leading (scenario) axis over a 1-D mesh of ``devices``."""
    devices = np.asarray(devices if devices is not None else jax.devices())
    return NamedSharding(Mesh(devices, ("batch",)), PartitionSpec("batch"))


# one compiled, structure-of-arrays metrics-only rollout, shared by every chunk
_batched_metrics = jax.jit(lambda sc, g: simulate_batch(sc, g, metrics_only=True))


def run(scenarios, gains, *, chunk_size=512, devices=None, progress=None):
    """Per-scenario metrics (a dict of numpy arrays, ``metric_columns``) of a batched Scenario."""
    return metric_columns(run_rollouts(scenarios, gains, chunk_size=chunk_size, devices=devices,
                                       progress=progress))


def run_rollouts(scenarios, gains, *, chunk_size=512, devices=None, progress=None):
    """The metrics-only rollouts of a batched Scenario, concatenated on the host.

    The batch runs in chunks of ``chunk_size`` (the last one padded), each chunk sharded
    across ``devices`` (default all). ``progress(done, total, seconds)`` is called per chunk.
    """
    check_scenario(scenarios)
    check_gains(gains)
    n = int(np.shape(scenarios.eta0)[0])
    devices = list(devices if devices is not None else jax.devices())
    chunk = min(chunk_size, n)
    chunk = int(math.ceil(chunk / len(devices)) * len(devices))  # divisible by the mesh
    sharding = batch_sharding(devices)
    parts = []
    start = time.perf_counter()
    for lo in range(0, n, chunk):
        hi = min(lo + chunk, n)
        part = jax.device_put(_pad(take(scenarios, lo, hi), chunk), sharding)
        rollout = jax.device_get(_batched_metrics(part, gains))
        parts.append(take(rollout, 0, hi - lo))
        if progress is not None:
            progress(hi, n, time.perf_counter() - start)
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *parts)


def wilson_interval(successes, n, z=1.959963984540054):
    """95 % Wilson score interval of a binomial proportion."""
    if n == 0:
        return (float("nan"), float("nan"))
    p = successes / n
    denom = 1 + z**2 / n
    centre = (p + z**2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z**2 / (4 * n**2)) / denom
    return (centre - half, centre + half)


def success(columns):
    """Envelope kept for the whole run (no violation, singularity or divergence)."""
    return ~(columns["violated"] | columns["singular"] | columns["diverged"])


def summarize_runs(columns, params):
    """success rate with its interval, percentiles, failure counts by fault type and thruster."""
    ok = success(columns)
    n = len(ok)
    pct = lambda x: {f"p{q}": float(np.nanpercentile(x, q)) if np.isfinite(x).any() else None
                     for q in (5, 25, 50, 75, 95)}
    settle = np.nanmax(np.where(np.isnan(columns["settling_time"]), np.inf, columns["settling_time"]), axis=1)
    kind = np.asarray(params["fault_type"])
    thr = np.asarray(params["fault_thruster"])
    return {
        "n": n,
        "success_rate": float(ok.mean()),
        "success_interval_95": wilson_interval(int(ok.sum()), n),
        "max_envelope_ratio": pct(columns["max_envelope_ratio"]),
        "settling_time_max_axis": pct(np.where(np.isinf(settle), np.nan, settle)),
        "settled_share": float(np.isfinite(settle).mean()),
        "observer_rms": pct(columns["observer_rms"]),
        "saturation_fraction": pct(columns["saturation_fraction"]),
        "stiffness": pct(columns["stiffness"]),
        "failures_by_fault_type": {t: {"failures": int((~ok & (kind == i)).sum()), "cases": int((kind == i).sum())}
                                   for i, t in enumerate(FAULT_TYPES)},
        "failures_by_thruster": {str(j + 1): {"failures": int((~ok & (thr == j) & (kind != 0)).sum()),
                                              "cases": int(((thr == j) & (kind != 0)).sum())}
                                 for j in range(N_THRUSTERS)},
        "ended": {"violated": int(columns["violated"].sum()), "singular": int(columns["singular"].sum()),
                  "diverged": int(columns["diverged"].sum())},
    }
