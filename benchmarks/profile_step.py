"""Where one closed-loop step spends its time (issue 4): each piece of the vector field timed
alone on the structure-of-arrays batch, plus two probes of XLA:CPU's code generation.

    python benchmarks/profile_step.py [--batch 256]   → results/profile_step.json

Every piece runs inside a 1000-iteration ``lax.scan`` whose carry feeds its input, so it
cannot be hoisted and dispatch is amortised; "ns per scenario" is the time of one
evaluation for one scenario of the batch. All numbers come from one run.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402

import uasnn_jax as u  # noqa: E402
from uasnn_jax.sim import rollout  # noqa: E402
from uasnn_jax.sim.closed_loop import closed_loop_rhs, initial_state, loop_constants  # noqa: E402
from uasnn_jax.control.controller import apply_input_matrix, control_law, nominal_drift  # noqa: E402
from uasnn_jax.physics.current import body_current  # noqa: E402
from uasnn_jax.control.envelope import envelope  # noqa: E402
from uasnn_jax.sim.integrator import rk4_step  # noqa: E402
from uasnn_jax.physics.kinematics import kinematics_apply  # noqa: E402
from uasnn_jax.physics.thrusters import fault_effectiveness  # noqa: E402
from uasnn_jax.control.trajectory import desired  # noqa: E402
from uasnn_jax.control.transform import clamp_to_band, error_state  # noqa: E402
from uasnn_jax.physics.vehicle import acceleration  # noqa: E402

N = 1000


def _fold(x, parts):
    """x + 1e-12 Σ parts (each reduced to the batch shape): keeps every part live."""
    total = sum(jnp.sum(p.reshape((-1,) + p.shape[-1:]), axis=0) for p in parts)
    return x + 1e-12 * total


def _time(f, x0, dt):
    def run(x):
        return jax.lax.scan(lambda x, i: (f(x, i * dt), None), x, jnp.arange(N))[0]
    compiled = jax.jit(run).lower(x0).compile()
    return _best_of(compiled, x0, 3) / N, compiled.as_text().count(" fusion(")


def _best_of(fn, arg, repeats):
    """The shortest of ``repeats`` timed calls, after one untimed warm-up call."""
    jax.block_until_ready(fn(arg))
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(arg))
        best = min(best, time.perf_counter() - t0)
    return best


def _explicit_kinematics(eta, x):
    """J(η) x with the entries of R and T written out from six shared sin/cos (a probe of
    XLA's fusion: same numbers as ``kinematics_apply``, far fewer transcendentals as written)."""
    phi, theta, psi = eta[3], eta[4], eta[5]
    cf, sf, ct, st, cp, sp = jnp.cos(phi), jnp.sin(phi), jnp.cos(theta), jnp.sin(theta), jnp.cos(psi), jnp.sin(psi)
    R = ((cp * ct, -sp * cf + cp * st * sf, sp * sf + cp * cf * st),
         (sp * ct, cp * cf + sf * st * sp, -cp * sf + st * sp * cf),
         (-st, ct * sf, ct * cf))
    T = ((1.0, sf * st / ct, cf * st / ct), (0.0, cf, -sf), (0.0, sf / ct, cf / ct))
    rows = lambda M, v: [sum(M[i][j] * v[j] for j in range(3)) for i in range(3)]
    return jnp.stack(rows(R, x[:3]) + rows(T, x[3:]))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--out", default="results")
    args = ap.parse_args()
    B = args.batch
    gains = u.paper_gains()
    sc = u.paper_scenario("straight", "abrupt", current_amplitude=0.25, duration=10.0)
    batch = u.stack_scenarios([sc] * B)
    const = rollout._batch_last(jax.vmap(loop_constants)(batch))
    s = rollout._batch_last(batch)
    g = jax.tree_util.tree_map(lambda a: a[..., None], gains)
    x0 = initial_state(s, g, const)
    z_a = jnp.full((6, B), 1e-3)
    rhs = lambda t, x: closed_loop_rhs(t, x, z_a, s, g, const)

    def err(x, t):
        rho = 1.0 + 1e-12 * x[0]
        es = error_state(clamp_to_band(0.1 * x[:6] / rho, const.lo, const.hi) * rho, x[6:12], rho, -0.01 * rho,
                         0.001 * rho, const.lo, const.hi, g.lam)
        return _fold(x, [es.s, es.V, es.r])

    def kin_jvp(x, t):
        eta, nu = x[:6], x[6:12]
        eta_dot = kinematics_apply(eta, nu)
        return _fold(x, [eta_dot, jax.jvp(lambda et: kinematics_apply(et, nu), (eta,), (eta_dot,))[1]])

    def law(x, t):
        es = error_state(clamp_to_band(0.1 * x[:6], const.lo, const.hi), x[6:12], 1.0 + 0 * x[:6],
                         0 * x[:6], 0 * x[:6], const.lo, const.hi, g.lam)
        return _fold(x, [control_law(g, es, x[6:12], x[12:18], z_a, s.aux_enabled, const.B0_pinv, const.m0, x[:6])])

    u8 = lambda x: jnp.concatenate([x[6:12], x[:2]])
    pieces = {
        "envelope ρ, ρ̇, ρ̈ (5)": lambda x, t: _fold(x, envelope(s.envelope, t + 1e-12 * x[0])),
        "desired trajectory η_d, η̇_d, η̈_d": lambda x, t: _fold(x, desired(s.trajectory, t + 1e-12 * x[0])),
        "fault effectiveness k(t)": lambda x, t: _fold(x, [fault_effectiveness(s.fault, t + 1e-12 * x[0])]),
        "J(η) ν": lambda x, t: _fold(x, [kinematics_apply(x[:6], x[6:12])]),
        "J(η) ν and J̇ ν (jvp)": kin_jvp,
        "body-frame current ν_c, ν̇_c": lambda x, t: _fold(x, body_current(s.current, t, x[:6], x[6:12])),
        "vehicle acceleration ν̇": lambda x, t: _fold(x, [acceleration(s.truth, x[:6], x[6:12], x[12:18],
                                                                        0.1 * x[18:24], 0.2 * x[18:24])]),
        "error transformation (12)–(18)": err,
        "nominal drift G (20)": lambda x, t: _fold(x, [nominal_drift(s.nominal, const.m0, x[:6], x[6:12],
                                                                      0.1 * x[6:12], 0.2 * x[6:12])]),
        "control law (25) (with its error transformation)": law,
        "H u (20)": lambda x, t: _fold(x, [apply_input_matrix(s.B0, const.m0, x[:6], u8(x))]),
        "one closed-loop vector field": lambda x, t: x + 1e-3 * rhs(t, x)[0],
        "one RK4 step (4 vector fields)": lambda x, t: rk4_step(rhs, t, x, s.dt)[0],
    }
    rows = []
    for name, f in pieces.items():
        seconds, fusions = _time(f, x0, s.dt)
        rows.append({"piece": name, "ns_per_scenario": seconds / B * 1e9, "us_per_batch": seconds * 1e6,
                     "fusions": fusions})
        print(json.dumps(rows[-1], ensure_ascii=False), flush=True)

    full = jax.jit(lambda b: u.simulate_batch(b, gains, metrics_only=True).metrics.max_ratio)
    jax.block_until_ready(full(batch))
    t0 = time.perf_counter()
    jax.block_until_ready(full(batch))
    step_s = (time.perf_counter() - t0) / sc.n_steps

    explicit, _ = _time(lambda x, t: _fold(x, [_explicit_kinematics(x[:6], x[6:12])]), x0, s.dt)
    assert float(jnp.max(jnp.abs(_explicit_kinematics(x0[:6], x0[6:12]) - kinematics_apply(x0[:6], x0[6:12])))) < 1e-12
    elementwise = {}
    xs = jnp.linspace(0.0, 3.0, 4_000_000)
    for name, op in (("multiply-add", lambda v: v * 1.0001 + 0.3), ("exp", jnp.exp), ("sin", jnp.sin),
                     ("cos", jnp.cos), ("divide", lambda v: 1.0 / (v + 1.0))):
        elementwise[name] = _best_of(jax.jit(op), xs, 5) / xs.size * 1e9
    result = {
        "batch": B, "dtype": "float64", "pieces": rows,
        "full_step_ns_per_scenario": step_s / B * 1e9,
        "probe_explicit_kinematics_ns_per_scenario": explicit / B * 1e9,
        "elementwise_ns_per_element": elementwise,
    }
    out = Path(args.out)
    out.mkdir(exist_ok=True)
    (out / "profile_step.json").write_text(json.dumps(result, indent=2, ensure_ascii=False) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "pieces"}, indent=2))


if __name__ == "__main__":
    main()
