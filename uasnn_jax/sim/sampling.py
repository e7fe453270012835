"""Monte Carlo draws over faults, model error, current, initial error and trajectory.

``sample_scenarios(key, n, spec)`` draws the parameters of n scenarios (a dict of (n, …)
arrays, no Python loop over n) and builds the batched Scenario with ``jax.vmap`` of
``build_scenario``, the same builder ``paper_scenario`` uses. TSPPC and PPC (or two gain sets)
see the same draws from the same key: common random numbers.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from ..control.controller import CONTROLLERS
from ..control.envelope import DELTA, ENVELOPE_PRESETS, paper_envelope
from ..control.trajectory import TRAJECTORY_TYPES, paper_trajectory
from ..physics.current import OceanCurrent
from ..physics.thrusters import FAULT_TYPES, N_THRUSTERS, fault_profile, fault_slot
from ..physics.vehicle import nominal_vehicle
from .scenario import DT, build_scenario, n_steps_of

MIN_PERIOD_STEPS = 10  # a sampled current's period spans at least this many steps


@dataclasses.dataclass(frozen=True)
class SamplerSpec:
    """Ranges of the sampled quantities (uniform on each interval unless said).

    The defaults are the fault-tolerance design (``SPEC_PRESETS["fault_tolerance"]``): draws
    mostly within the thrust budget, initial errors the transient absorbs, faults after it, so
    that what is lost after a fault's onset is a measurable share (docs/montecarlo.md).
    ``SPEC_PRESETS["wide"]`` is the earlier, wider design (currents up to 1 m/s, initial errors
    up to 0.95 ρ₀, onsets from 5 s), most of whose losses no controller could avoid.
    """

    fault_types: tuple = FAULT_TYPES  # drawn with equal probability
    second_fault_probability: float = 0.25  # a second, different faulty thruster
    onset: tuple = (20.0, 80.0)  # s: after the initial transient (the paper's faults start at 20 and 50 s)
    severity: tuple = (0.1, 1.0)  # k reached, up to total loss
    ramp: tuple = (5.0, 40.0)  # s, incipient only
    ripple: tuple = (0.0, 0.1)  # incipient ripple amplitude
    on_time: tuple = (5.0, 30.0)  # s, intermittent
    off_time: tuple = (5.0, 30.0)  # s, intermittent
    model_error: float = 0.2  # Δ per coefficient in ±model_error
    current_amplitude: tuple = (0.0, 0.7)  # m/s: mostly within the thrust budget (docs/montecarlo.md)
    current_period: tuple = (30.0, 120.0)  # s
    current_phase: tuple = (-math.pi, math.pi)
    current_heading: tuple = (-math.pi, math.pi)
    initial_error: tuple = (0.1, 0.7)  # |e_i(0)| / ρ₀, random sign per axis: a transient the envelope absorbs
    max_initial_pitch: float = 1.5  # rad: |θ(0)| capped (the paper's start), clear of π/2
    trajectories: tuple = TRAJECTORY_TYPES
    u_max: float = 60.0
    envelope: str = "table3"
    delta: float = DELTA  # δ of (4): 0 (Table 3) keeps each e_i on its initial side; 1 asks |e_i| < ρ_i only
    duration: float = 100.0
    dt: float = DT

    def __post_init__(self):
        def fail(name, why):
            raise ValueError(f"SamplerSpec.{name}: {why}, got {getattr(self, name)!r}")

        for name in _RANGES:
            value = getattr(self, name)
            if not (isinstance(value, (tuple, list)) and len(value) == 2):
                fail(name, "must be a pair (lo, hi)")
            lo, hi = value
            if not (_is_number(lo) and _is_number(hi) and math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                fail(name, "need finite numbers lo ≤ hi")
        if not 0 <= self.severity[0] <= self.severity[1] <= 1:
            fail("severity", "must lie in [0, 1]")
        if not 0 < self.initial_error[0] <= self.initial_error[1] < 1:
            fail("initial_error", "must lie in (0, 1) (a share of ρ₀ inside the open band)")
        for name in ("onset", "ramp", "ripple", "off_time", "current_amplitude"):
            if getattr(self, name)[0] < 0:
                fail(name, "must be ≥ 0")
        for name in ("on_time", "current_period"):
            if getattr(self, name)[0] <= 0:
                fail(name, "must be > 0")
        if not (_is_number(self.second_fault_probability) and 0 <= self.second_fault_probability <= 1):
            fail("second_fault_probability", "must lie in [0, 1]")
        if not (_is_number(self.model_error) and 0 <= self.model_error < 1):
            fail("model_error", "must lie in [0, 1)")
        if not (_is_number(self.max_initial_pitch) and 0 < self.max_initial_pitch < math.pi / 2 - 0.01):
            fail("max_initial_pitch", "must lie in (0, π/2 − 0.01)")
        for name, known in (("fault_types", FAULT_TYPES), ("trajectories", TRAJECTORY_TYPES)):
            value = tuple(getattr(self, name))
            if not value or set(value) - set(known):
                fail(name, f"must be a non-empty subset of {list(known)}")
            if len(set(value)) != len(value):  # a repeated entry would silently reweight the draw
                fail(name, "must not repeat an entry (each is drawn with equal probability)")
        for name in ("current_phase", "current_heading"):
            if max(abs(v) for v in getattr(self, name)) > 2 * math.pi:
                fail(name, "must lie in [−2π, 2π] (an angle in radians)")
        if _is_number(self.dt) and self.current_period[0] < MIN_PERIOD_STEPS * self.dt:
            fail("current_period", f"must be ≥ {MIN_PERIOD_STEPS} dt = {MIN_PERIOD_STEPS * self.dt:g} s (the current "
                 "must be resolved by the step)")
        if self.envelope not in ENVELOPE_PRESETS:
            fail("envelope", f"must be one of {sorted(ENVELOPE_PRESETS)}")
        if not (_is_number(self.delta) and 0 <= self.delta <= 1):
            fail("delta", "must lie in [0, 1]")
        if not (_is_number(self.u_max) and self.u_max > 0):
            fail("u_max", "must be > 0")
        n_steps_of(self.duration, self.dt)  # dt > 0, duration a whole number of steps

    @property
    def n_steps(self) -> int:
        return n_steps_of(self.duration, self.dt)

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, data: dict, where="spec") -> "SamplerSpec":
        """A spec from a mapping (a spec file's content); unknown keys are refused by name."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"{where}: unknown SamplerSpec field(s) {unknown}; known: {sorted(known)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


_RANGES = ("onset", "severity", "ramp", "ripple", "on_time", "off_time", "current_amplitude", "current_period",
           "current_phase", "current_heading", "initial_error")


def _is_number(x):
    return isinstance(x, (int, float)) and not isinstance(x, bool)


SPEC_PRESETS = {
    "fault_tolerance": SamplerSpec(),
    "wide": SamplerSpec(onset=(5.0, 80.0), current_amplitude=(0.0, 1.0), initial_error=(0.3, 0.95)),
    # the envelope's magnitude only (δ = 1): the specification a law without (4)'s sign condition can meet
    "symmetric": SamplerSpec(delta=1.0),
}


def _uniform(key, n, bounds, dtype):
    return jax.random.uniform(key, (n,), dtype, minval=bounds[0], maxval=bounds[1])


def _fault_draws(key, n, spec, dtype):
    """The parameters of one fault slot for n scenarios (a dict of (n,) arrays)."""
    ks = jax.random.split(key, 8)
    allowed = jnp.asarray([FAULT_TYPES.index(f) for f in spec.fault_types])
    return dict(
        kind=allowed[jax.random.randint(ks[0], (n,), 0, len(allowed))],
        thruster=jax.random.randint(ks[1], (n,), 0, N_THRUSTERS),
        onset=_uniform(ks[2], n, spec.onset, dtype),
        severity=_uniform(ks[3], n, spec.severity, dtype),
        ramp=_uniform(ks[4], n, spec.ramp, dtype),
        amplitude=_uniform(ks[5], n, spec.ripple, dtype),
        on_time=_uniform(ks[6], n, spec.on_time, dtype),
        off_time=_uniform(ks[7], n, spec.off_time, dtype),
    )


def draw_parameters(key, n, spec: SamplerSpec, dtype=None):
    """The sampled parameters of n scenarios: a dict of (n, …) arrays, each the value that
    ``build_scenario`` receives (a parameter its fault type does not use is recorded as unused:
    0, or −1 for the thruster of an absent second fault)."""
    dtype = dtype or jnp.result_type(float)
    k_fault1, k_fault2, k_second, k_model, k_cur, k_e0, k_sign, k_traj = jax.random.split(key, 8)
    none = FAULT_TYPES.index("none")
    f1 = _fault_draws(k_fault1, n, spec, dtype)
    f2 = _fault_draws(k_fault2, n, spec, dtype)
    second = jax.random.uniform(k_second, (n,)) < spec.second_fault_probability
    f2["kind"] = jnp.where(second, f2["kind"], none)
    # the second fault sits on a different thruster
    f2["thruster"] = (f1["thruster"] + 1 + f2["thruster"] % (N_THRUSTERS - 1)) % N_THRUSTERS

    nominal = nominal_vehicle(dtype)
    leaves, treedef = jax.tree_util.tree_flatten(nominal)
    keys = jax.random.split(k_model, len(leaves))
    delta = jax.tree_util.tree_unflatten(treedef, [
        jax.random.uniform(k, (n,) + np.shape(x), dtype, -spec.model_error, spec.model_error)
        for k, x in zip(keys, leaves)])

    kc = jax.random.split(k_cur, 4)
    allowed = jnp.asarray([TRAJECTORY_TYPES.index(t) for t in spec.trajectories])
    rho0 = paper_envelope(spec.envelope, dtype=dtype).rho0
    fraction = jax.random.uniform(k_e0, (n, 6), dtype, spec.initial_error[0], spec.initial_error[1])
    sign = jnp.where(jax.random.bernoulli(k_sign, 0.5, (n, 6)), 1.0, -1.0).astype(dtype)
    magnitude = fraction * rho0
    magnitude = magnitude.at[:, 4].set(jnp.minimum(magnitude[:, 4], spec.max_initial_pitch))

    def fault_fields(prefix, d, present):
        """What each slot's type uses (``fault_slot``'s rule), so the record says what was flown."""
        used = lambda name, value: jnp.where(d["kind"] == FAULT_TYPES.index(name), value, 0.0)
        return {f"{prefix}type": d["kind"], f"{prefix}thruster": jnp.where(present, d["thruster"], -1),
                f"{prefix}onset": d["onset"], f"{prefix}severity": jnp.where(d["kind"] == none, 0.0, d["severity"]),
                f"{prefix}ramp": used("incipient", d["ramp"]), f"{prefix}ripple": used("incipient", d["amplitude"]),
                f"{prefix}on_time": jnp.where(d["kind"] == FAULT_TYPES.index("intermittent"), d["on_time"], 1.0),
                f"{prefix}off_time": used("intermittent", d["off_time"])}

    return {
        **fault_fields("fault_", f1, jnp.ones((n,), bool)),
        **fault_fields("second_fault_", f2, second),
        "current_amplitude": _uniform(kc[0], n, spec.current_amplitude, dtype),
        "current_period": _uniform(kc[1], n, spec.current_period, dtype),
        "current_phase": _uniform(kc[2], n, spec.current_phase, dtype),
        "current_heading": _uniform(kc[3], n, spec.current_heading, dtype),
        "trajectory": allowed[jax.random.randint(k_traj, (n,), 0, len(allowed))],
        "initial_error": sign * magnitude,
        **{f"model_error_{name}": getattr(delta, name) for name in
           ("mass", "inertia", "added_mass", "damping_linear", "damping_quadratic", "bg")},
    }


def scenario_of_draw(p, spec: SamplerSpec, controller="tsppc", dtype=None):
    """One Scenario from one draw of ``draw_parameters`` (unbatched; ``vmap`` batches it), in the draw's
    float dtype unless ``dtype`` is given (float32 draws fly a float32 scenario)."""
    dtype = dtype or jnp.result_type(p["fault_onset"])
    slot = lambda prefix: fault_slot(p[f"{prefix}type"], jnp.maximum(p[f"{prefix}thruster"], 0), p[f"{prefix}onset"],
                                     p[f"{prefix}severity"], p[f"{prefix}ramp"], p[f"{prefix}ripple"],
                                     p[f"{prefix}on_time"], p[f"{prefix}off_time"], dtype=dtype)
    nominal = nominal_vehicle(dtype)
    delta = type(nominal)(**{name: p[f"model_error_{name}"] for name in
                             ("mass", "inertia", "added_mass", "damping_linear", "damping_quadratic", "bg")},
                          gravity=jnp.zeros((), dtype))
    current = OceanCurrent(amplitude=p["current_amplitude"], omega=2 * math.pi / p["current_period"],
                           phase=p["current_phase"], heading=p["current_heading"])
    return build_scenario(
        trajectory=paper_trajectory(p["trajectory"], dtype),
        envelope=paper_envelope(spec.envelope, dtype=dtype, delta=spec.delta),
        current=current, fault=fault_profile(slot("fault_"), slot("second_fault_")),
        initial_error=p["initial_error"], n_steps=spec.n_steps, controller=controller, model_error=delta,
        u_max=spec.u_max, dt=spec.dt, dtype=dtype)


def sample_scenarios(key, n, spec: SamplerSpec = SamplerSpec(), controller="tsppc", dtype=None):
    """n scenarios (a batched Scenario) and the sampled parameters (a dict of (n, …) arrays).

    The same key gives the same draws for every ``controller`` (common random numbers).
    """
    if controller not in CONTROLLERS:
        raise ValueError(f"controller: unknown value {controller!r}; choose one of {sorted(CONTROLLERS)}")
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n: must be a positive integer, got {n!r}")
    params = draw_parameters(key, n, spec, dtype)
    build = functools.partial(scenario_of_draw, spec=spec, controller=controller, dtype=dtype)
    return jax.vmap(build)(params), params
