"""The ``uasnn`` command line: a thin layer over the library."""

from __future__ import annotations

import argparse
import json
import sys
import time


def _enable_precision(args):
    import jax

    jax.config.update("jax_enable_x64", not getattr(args, "float32", False))


def _format_summary(s: dict) -> str:
    axes = s["axes"]
    fmt = lambda v: "—" if v is None else f"{v:.4g}"
    lines = [
        f"max |e|/ρ            {fmt(s['max_envelope_ratio'])}",
        f"violated             {s['violated']}  (t = {fmt(s['t_violation'])} s)",
        f"singular / diverged  {s['singular']} / {s['diverged']}",
        "settling time (s)    " + "  ".join(f"{a}:{fmt(v)}" for a, v in zip(axes, s["settling_time"])),
        "final |e|            " + "  ".join(f"{a}:{fmt(v)}" for a, v in zip(axes, s["final_abs_error"])),
        f"saturation fraction  {fmt(s['saturation_fraction'])}",
        f"observer RMS (t≥20)  {fmt(s['observer_rms'])}",
        f"κ₁ min, κ₂ min, κ₃   {fmt(s['kappa1_min'])}, {fmt(s['kappa2_min'])}, {fmt(s['kappa3'])}",
        f"stiffness            {fmt(s['stiffness'])}",
        f"max ‖z_a‖            {fmt(s['za_norm_max'])}",
    ]
    return "\n".join(lines)


def cmd_simulate(args) -> int:
    import jax

    import uasnn_jax as u

    sc = u.paper_scenario(args.case, args.fault, envelope=args.envelope, controller=args.controller,
                          u_max=args.u_max, current_amplitude=args.current, dt=args.dt,
                          duration=args.duration, aux=args.aux)
    t0 = time.perf_counter()
    ro = jax.block_until_ready(u.simulate(sc, u.paper_gains(), metrics_only=True))
    wall = time.perf_counter() - t0
    summary = u.summarize(ro)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"{args.case} / {args.fault} / {args.controller} / envelope {args.envelope} / "
              f"A = {args.current} m/s / u_max = {args.u_max} N / {sc.n_steps} steps ({wall:.2f} s incl. compile)")
        print(_format_summary(summary))
    return 0


def cmd_reproduce(args) -> int:
    from .reproduce import reproduce

    reproduce(out=args.out, duration=args.duration, dt=args.dt, save_every=args.save_every)
    return 0


def _positive_int(text):
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {value}")
    return value


def cmd_montecarlo(args) -> int:
    from .mc_study import montecarlo_study
    from .montecarlo import SamplerSpec

    controllers = ("tsppc", "ppc") if args.controller == "both" else (args.controller,)
    spec = SamplerSpec(duration=args.duration, u_max=args.u_max)
    montecarlo_study(n=args.n, seed=args.seed, controllers=controllers, out=args.out,
                     chunk_size=args.chunk, spec=spec)
    return 0


def cmd_tune(args) -> int:
    from tuning.report import tune_study
    from tuning.train import TuneConfig

    cfg = TuneConfig(iterations=args.iterations, batch=args.batch, heldout=args.heldout, seed=args.seed,
                     learning_rate=args.lr, duration=args.duration, mode=args.mode,
                     tune_envelope=args.tune_envelope)
    tune_study(cfg, out=args.out, resume=args.resume)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="uasnn", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("simulate", help="run one paper case and print its summary")
    s.add_argument("--case", default="straight", choices=["straight", "spiral"])
    s.add_argument("--fault", default="incipient", choices=["none", "incipient", "intermittent", "abrupt"])
    s.add_argument("--envelope", default="table3", choices=["table3", "tf20"])
    s.add_argument("--controller", default="tsppc", choices=["tsppc", "ppc"])
    s.add_argument("--aux", default="faithful", choices=["faithful", "variant", "off"])
    s.add_argument("--current", type=float, default=0.25, help="current amplitude A in m/s (paper: 2.0)")
    s.add_argument("--u-max", type=float, default=60.0, help="thrust limit per thruster (N)")
    s.add_argument("--dt", type=float, default=0.01)
    s.add_argument("--duration", type=float, default=100.0)
    s.add_argument("--json", action="store_true", help="print the summary as JSON")
    s.add_argument("--float32", action="store_true", help="run in float32 (default float64)")
    s.set_defaults(func=cmd_simulate)

    r = sub.add_parser("reproduce", help="rerun the paper's Section V: figures, summary.md/json")
    r.add_argument("--out", default="results/paper")
    r.add_argument("--duration", type=float, default=100.0, help="seconds per rollout")
    r.add_argument("--dt", type=float, default=0.01)
    r.add_argument("--save-every", type=int, default=10, help="record every k-th step for figures")
    r.add_argument("--float32", action="store_true")
    r.set_defaults(func=cmd_reproduce)

    m = sub.add_parser("montecarlo", help="sampled faults, model error, currents: success rates")
    m.add_argument("--n", type=_positive_int, default=4096, help="scenarios per controller")
    m.add_argument("--seed", type=int, default=0)
    m.add_argument("--controller", default="both", choices=["tsppc", "ppc", "both"])
    m.add_argument("--out", default="results/mc")
    m.add_argument("--chunk", type=_positive_int, default=512, help="scenarios per compiled chunk")
    m.add_argument("--duration", type=float, default=100.0)
    m.add_argument("--u-max", type=float, default=60.0)
    m.add_argument("--float32", action="store_true")
    m.set_defaults(func=cmd_montecarlo)

    t = sub.add_parser("tune", help="gradient gain tuning under the Lyapunov conditions (26)")
    t.add_argument("--iterations", type=_positive_int, default=200)
    t.add_argument("--batch", type=_positive_int, default=32)
    t.add_argument("--heldout", type=_positive_int, default=256)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--lr", type=float, default=0.05)
    t.add_argument("--duration", type=float, default=100.0)
    t.add_argument("--mode", default="reverse", choices=["reverse", "forward"])
    t.add_argument("--tune-envelope", action="store_true", help="also train k and t_f of (5)")
    t.add_argument("--resume", action="store_true")
    t.add_argument("--out", default="results/tuning")
    t.add_argument("--float32", action="store_true")
    t.set_defaults(func=cmd_tune)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _enable_precision(args)
    try:
        return args.func(args)
    except ValueError as exc:  # bad values: a message, not a traceback
        print(f"uasnn {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
