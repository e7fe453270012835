"""Thrusters: allocation B₀, saturation and loss-of-effectiveness faults (docs/model.md §2, (35)–(37)).

τ = B₀ (I − K(t)) u_c,  u_c = sat(u),  K = diag(k₁ … k₈), k_i ∈ [0, 1].

A fault profile is data: a ``FaultProfile`` holds the parameters of a few fault
"slots", each acting on one thruster, and ``fault_effectiveness`` evaluates k(t) for all
eight thrusters (``slot_levels``, then ``on_thrusters``) with the same arithmetic for every
profile, so ``vmap`` can batch incipient, intermittent and abrupt faults on different
thrusters together.
"""

from __future__ import annotations

import inspect
import math

import jax.numpy as jnp

from .._pytree import pytree_dataclass

N_THRUSTERS = 8
N_FAULT_SLOTS = 2  # up to two faulty thrusters at once

_S = 1.0 / math.sqrt(2.0)
# docs/model.md §2 layout: positions r_i (m) and unit directions d_i in the body frame.
THRUSTER_POSITIONS = (
    (0.60, 0.45, 0.0), (0.60, -0.45, 0.0), (-0.60, 0.45, 0.0), (-0.60, -0.45, 0.0),
    (0.50, 0.45, 0.0), (0.50, -0.45, 0.0), (-0.50, 0.45, 0.0), (-0.50, -0.45, 0.0),
)
THRUSTER_DIRECTIONS = (
    (_S, -_S, 0.0), (_S, _S, 0.0), (_S, _S, 0.0), (_S, -_S, 0.0),
    (0.0, 0.0, 1.0), (0.0, 0.0, 1.0), (0.0, 0.0, 1.0), (0.0, 0.0, 1.0),
)
U_MAX = 60.0  # N per thruster (85 N in the TSPPC-vs-PPC comparison)


def thruster_matrix(positions=THRUSTER_POSITIONS, directions=THRUSTER_DIRECTIONS, dtype=None):
    """B₀ (6×n): column i is [d_i; r_i × d_i]."""
    dtype = dtype or jnp.result_type(float)
    r = jnp.asarray(positions, dtype=dtype)
    d = jnp.asarray(directions, dtype=dtype)
    return jnp.concatenate([d, jnp.cross(r, d)], axis=1).T


def saturate(u, u_max):
    """sat(u_i) = min(|u_i|, u_max,i) sgn(u_i)."""
    return jnp.clip(u, -u_max, u_max)


@pytree_dataclass
class FaultProfile:
    """Parameters of ``N_FAULT_SLOTS`` loss-of-effectiveness faults (each field shape (slots,)).

    Slot j acts on thruster ``thruster[j]`` (0-based) from ``onset[j]`` on. With τ = t − onset:
      base(τ) = severity · clip(τ / ramp, 0, 1) + amplitude · sin(ω_ramp τ)          (τ < ramp)
              = severity + amplitude · sin(ω_hold (τ − ramp))                       (τ ≥ ramp)
      gate(τ) = 1 while on (τ mod (on + off) < on, or off = 0, or t ≥ permanent_after)
      k_j(t)  = clip(base, 0, 1) · gate · [τ ≥ 0].
    Incipient (35), intermittent (36) and abrupt (37) are points in this space.
    """

    thruster: jnp.ndarray  # int, 0-based thruster index
    onset: jnp.ndarray  # s
    severity: jnp.ndarray  # k level reached, in [0, 1]
    ramp: jnp.ndarray  # s, 0 = step
    amplitude: jnp.ndarray  # sinusoidal ripple
    omega_ramp: jnp.ndarray  # rad/s during the ramp
    omega_hold: jnp.ndarray  # rad/s after the ramp
    on_time: jnp.ndarray  # s, intermittent on-duration
    off_time: jnp.ndarray  # s, intermittent off-duration (0: never off)
    permanent_after: jnp.ndarray  # s, after this time the fault stays on


FAULT_TYPES = ("none", "incipient", "intermittent", "abrupt")  # fault type codes 0–3
RIPPLE_OMEGA_RAMP = math.pi / 5.0  # rad/s, the ripple of (35) during its ramp
RIPPLE_OMEGA_HOLD = math.pi / 10.0  # rad/s, the ripple of (35) after it
# (35)–(37) as parameters of ``fault_slot`` (each acts on one thruster)
PAPER_FAULT_PARAMETERS = {
    "none": dict(onset=0.0, severity=0.0),
    "incipient": dict(onset=20.0, severity=0.5, ramp=40.0, amplitude=0.1),  # (35)
    "intermittent": dict(onset=20.0, severity=0.6, on_time=30.0, off_time=20.0, permanent_after=70.0),  # (36)
    "abrupt": dict(onset=50.0, severity=0.6),  # (37)
}


def fault_slot(kind, thruster, onset, severity, ramp=0.0, amplitude=0.0, on_time=1.0, off_time=0.0,
               permanent_after=math.inf, dtype=None):
    """The fields of one fault slot (a dict of arrays) from a fault type code (an index of
    ``FAULT_TYPES``) and its parameters. Each parameter acts only where its type uses it:
    "none" has severity 0, the ramp and ripple belong to "incipient", the on/off times to
    "intermittent". Array inputs of any common shape work (``vmap`` batches draws)."""
    dtype = dtype or jnp.result_type(float)
    kind = jnp.asarray(kind)
    is_ = lambda name: kind == FAULT_TYPES.index(name)
    f = lambda x: jnp.asarray(x, dtype)
    zero, one = jnp.zeros_like(f(onset)), jnp.ones_like(f(onset))
    return dict(
        thruster=jnp.asarray(thruster, jnp.int32),
        onset=f(onset),
        severity=jnp.where(is_("none"), zero, f(severity)),
        ramp=jnp.where(is_("incipient"), f(ramp), zero),
        amplitude=jnp.where(is_("incipient"), f(amplitude), zero),
        omega_ramp=f(RIPPLE_OMEGA_RAMP) * one,
        omega_hold=f(RIPPLE_OMEGA_HOLD) * one,
        on_time=jnp.where(is_("intermittent"), f(on_time), one),
        off_time=jnp.where(is_("intermittent"), f(off_time), zero),
        permanent_after=jnp.where(is_("intermittent"), f(permanent_after), f(math.inf) * one),
    )


def paper_fault_parameters(name) -> dict:
    """Every keyword parameter of ``fault_slot`` for the paper's fault ``name`` (``PAPER_FAULT_PARAMETERS``
    over ``fault_slot``'s defaults): one structure for every fault type, so a program that takes them as
    data serves all four."""
    defaults = {k: p.default for k, p in inspect.signature(fault_slot).parameters.items()
                if p.default is not inspect.Parameter.empty and k != "dtype"}
    return {**defaults, **PAPER_FAULT_PARAMETERS[name]}


def fault_profile(*slots) -> FaultProfile:
    """A FaultProfile from up to ``N_FAULT_SLOTS`` slots (``fault_slot``); missing slots are
    inactive. The slot axis is the first axis of every field."""
    if not 1 <= len(slots) <= N_FAULT_SLOTS:
        raise ValueError(f"fault_profile: 1 to {N_FAULT_SLOTS} slots, got {len(slots)}")
    inactive = fault_slot(FAULT_TYPES.index("none"), 0, 0.0, 0.0, dtype=slots[0]["onset"].dtype)
    inactive = {k: jnp.broadcast_to(v, jnp.shape(slots[0][k])) for k, v in inactive.items()}
    slots = list(slots) + [inactive] * (N_FAULT_SLOTS - len(slots))
    return FaultProfile(**{name: jnp.stack([s[name] for s in slots]) for name in slots[0]})


def paper_fault(name="incipient", thruster=0, dtype=None) -> FaultProfile:
    """(35) incipient, (36) intermittent, (37) abrupt or no fault, on one thruster (0-based)."""
    params = PAPER_FAULT_PARAMETERS[name]
    return fault_profile(fault_slot(FAULT_TYPES.index(name), thruster, dtype=dtype, **params))


def no_fault(thruster=0, dtype=None) -> FaultProfile:
    """k(t) ≡ 0 (``thruster`` is accepted for a uniform signature and ignored)."""
    return paper_fault("none", thruster, dtype)


def incipient_fault(thruster=0, dtype=None) -> FaultProfile:
    """(35): 0 for t < 20; 0.5/40 t − 0.25 + 0.1 sin(π t/5 − 4π) on [20, 60); 0.5 + 0.1 sin(π t/10 − 6π)."""
    return paper_fault("incipient", thruster, dtype)


def intermittent_fault(thruster=0, dtype=None) -> FaultProfile:
    """(36): 0.6 on [20, 50), 0 on [50, 70), 0.6 from 70 s on."""
    return paper_fault("intermittent", thruster, dtype)


def abrupt_fault(thruster=0, dtype=None) -> FaultProfile:
    """(37): 0 for t < 50, 0.6 from 50 s on."""
    return paper_fault("abrupt", thruster, dtype)


def slot_levels(fault: FaultProfile, t):
    """k_j(t) of every fault slot j (slots first, then the batch): the time-dependent part of k(t),
    every transcendental of it. The ripple's two phases, during the ramp and after it, share one sine
    of the phase that applies."""
    tau = t - fault.onset
    ramp_safe = jnp.where(fault.ramp > 0, fault.ramp, 1.0)
    in_ramp = tau < fault.ramp
    level = fault.severity * jnp.where(fault.ramp > 0, jnp.clip(tau / ramp_safe, 0.0, 1.0), 1.0)
    ripple = fault.amplitude * jnp.sin(jnp.where(in_ramp, fault.omega_ramp * tau, fault.omega_hold * (tau - fault.ramp)))
    period = fault.on_time + fault.off_time
    period_safe = jnp.where(period > 0, period, 1.0)
    on = (fault.off_time <= 0) | (jnp.mod(jnp.maximum(tau, 0.0), period_safe) < fault.on_time)
    on = on | (t >= fault.permanent_after)
    return jnp.clip(level + ripple, 0.0, 1.0) * (on & (tau >= 0)).astype(level.dtype)


def on_thrusters(fault: FaultProfile, k_slot):
    """k ∈ [0, 1]⁸ of the eight thrusters from the slots' levels ``k_slot`` (``slot_levels``): two
    slots on one thruster compose multiplicatively, 1 − k = Π (1 − k_j). Arithmetic only, so the
    rollout tabulates the slots' levels and expands them here, in the step, without evaluating a
    transcendental once per thruster."""
    thrusters = jnp.arange(N_THRUSTERS).reshape((1, N_THRUSTERS) + (1,) * (k_slot.ndim - 1))
    onehot = (fault.thruster[:, None] == thrusters).astype(k_slot.dtype)  # (slots, 8, *batch)
    return 1.0 - jnp.prod(1.0 - onehot * k_slot[:, None], axis=0)


def fault_effectiveness(fault: FaultProfile, t):
    """k(t) ∈ [0, 1]⁸, the loss of effectiveness of every thruster (docs/model.md §2, clipped)."""
    return on_thrusters(fault, slot_levels(fault, t))
