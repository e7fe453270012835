"""The ``uasnn`` command line: a thin layer over the library.

Choices come from the library's registries and defaults from its constants, so the CLI cannot
drift from the API. Every expected failure is one line on stderr and an exit code:
2 a bad value or input file, 3 an operating-system error (permission, disk), 130 interrupted
(Ctrl-C; no partial result folder is left behind).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from .control.controller import CONTROLLERS
from .control.envelope import ENVELOPE_PRESETS
from .control.trajectory import PAPER_TRAJECTORIES
from .physics.thrusters import PAPER_FAULT_PARAMETERS, U_MAX
from .sim.runner import CHUNK_SIZE
from .sim.sampling import SPEC_PRESETS
from .sim.scenario import DEFAULT_CURRENT, DT, DURATION

EXIT_BAD_INPUT, EXIT_OS_ERROR, EXIT_INTERRUPTED = 2, 3, 130


def _enable_precision(args):
    import jax

    jax.config.update("jax_enable_x64", not getattr(args, "float32", False))


def _gains(args):
    """The Table 4 gains, or those of ``--gains FILE`` (validated)."""
    from .control.gains import paper_gains
    from .output.records import load_gains

    if getattr(args, "gains", None) is None:
        if getattr(args, "allow_unstable_gains", False):
            raise ValueError("--allow-unstable-gains: applies to a --gains file; the Table 4 gains satisfy (26)")
        return paper_gains(), None
    return load_gains(args.gains, allow_unstable=args.allow_unstable_gains)


SEED_LIMIT = 2**63  # a PRNG seed is a signed 64-bit integer


def _seed(text) -> int:
    """--seed: an integer in [0, 2⁶³) (argparse names the option in its error)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer in [0, 2^63), got {text!r}") from None
    if not 0 <= value < SEED_LIMIT:
        raise argparse.ArgumentTypeError(f"must be an integer in [0, 2^63), got {text}")
    return value


def gains_flight_label(path, envelope, law="tsppc") -> str:
    """The label of a ``--gains FILE`` flight: the file's law at its gains, with its tuned envelope when
    it has one (``tsppc@tuned_gains``, ``tsppc@tuned_gains+envelope``, ``pid@tuned_gains``): "@" never
    appears in a controller's name, so it cannot collide with a flight at the default gains."""
    stem = "".join(c if c.isalnum() or c in "_.-" else "_" for c in Path(path).stem) or "gains"
    return f"{law}@{stem}" + ("+envelope" if envelope is not None else "")


BASELINES = ("pid", "smc")  # laws without an envelope of their own: they fly the "tsppc" scenarios


def _controllers(text):
    """--controller of montecarlo: names of ``CONTROLLERS`` or ``BASELINES``, comma-separated (or both)."""
    names = ["tsppc", "ppc"] if text == "both" else [c.strip() for c in text.split(",")]
    known = list(CONTROLLERS) + list(BASELINES)
    for name in names:
        if name not in known:
            raise argparse.ArgumentTypeError(f"unknown controller {name!r}; choose from {', '.join(known)} "
                                             "(comma-separated) or both")
    if len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"a controller is named twice in {text!r}")
    return tuple(names)


def _default_flight(name):
    """A flight at a law's default gains: Table 4 for the TSPPC/PPC variants, the untuned defaults of a
    baseline (tune it with ``uasnn tune --controller``, fly the file with --gains)."""
    from .control import paper_gains, pid_gains, smc_gains
    from .studies.montecarlo import Flight

    if name in BASELINES:
        return Flight(name, "tsppc", {"pid": pid_gains, "smc": smc_gains}[name]())
    return Flight(name, name, paper_gains())


def _gains_flight(path, allow_unstable):
    from .output.records import load_gains
    from .studies.montecarlo import Flight

    gains, record = load_gains(path, allow_unstable=allow_unstable)
    law = record.get("controller", "tsppc")
    envelope = None if not record.get("envelope") else (record["envelope"]["k"], record["envelope"]["tf"])
    return Flight(gains_flight_label(path, envelope, law), "tsppc", gains, envelope), record


def _format_summary(s: dict) -> str:
    from .physics.kinematics import AXES

    fmt = lambda v: "—" if v is None or (isinstance(v, float) and v != v) else f"{v:.4g}"
    lines = [
        f"max |e|/ρ              {fmt(s['max_ratio'])}",
        f"violated               {s['violated']}  (rollout ended at t = {fmt(s['t_end'])} s)",
        f"singular / diverged    {s['singular']} / {s['diverged']}",
        "settling time (s)      " + "  ".join(f"{a}:{fmt(v)}" for a, v in zip(AXES, s["settling_time"])),
        "final |e|              " + "  ".join(f"{a}:{fmt(v)}" for a, v in zip(AXES, s["final_abs_error"])),
        f"saturation fraction    {fmt(s['saturation_fraction'])}",
        f"observer RMS / D RMS   {fmt(s['observer_relative'])}  (t ≥ 20 s)",
        f"stiffness              {fmt(s['stiffness'])}",
    ]
    if "kappa1_min" in s:  # TSPPC's own: the κ's of (26) and the auxiliary system
        lines += [f"κ₁ min, κ₂ min, κ₃     {fmt(s['kappa1_min'])}, {fmt(s['kappa2_min'])}, {fmt(s['kappa3'])}",
                  f"max ‖z_a‖              {fmt(s['za_norm_max'])}"]
    return "\n".join(lines)


def _replayed(args):
    """The Scenario of ``--scenario FILE`` (``output.records.load_scenario_file``) and its description."""
    import jax.numpy as jnp

    from .output.records import load_scenario_file
    from .sim.sampling import scenario_of_draw
    from .sim.validation import check_scenario

    given = [f"--{k.replace('_', '-')}" for k in PAPER_CASE if getattr(args, k) is not None]
    if given:
        raise ValueError(f"--scenario: the file fixes the scenario; drop {', '.join(given)}")
    spec, draw, _ = load_scenario_file(args.scenario, args.index)
    sc = scenario_of_draw({k: jnp.asarray(v) for k, v in draw.items()}, spec, controller=args.controller)
    check_scenario(sc)
    where = args.scenario if args.index is None else f"{args.scenario} [{args.index}]"
    return sc, f"{where} / {args.controller}"


def cmd_simulate(args) -> int:
    import jax

    from .analysis.summary import Summary
    from .output.records import dumps
    from .sim.rollout import simulate
    from .sim.scenario import paper_scenario

    gains, record = _gains(args)
    if args.scenario is not None:
        if record is not None and record.get("envelope"):
            raise ValueError(f"--gains: {args.gains} carries a tuned envelope; a replayed scenario flies its file's")
        sc, title = _replayed(args)
    else:
        if args.index is not None:
            raise ValueError("--index: picks a counterexample of a --scenario file; there is none")
        for key, value in PAPER_CASE.items():
            setattr(args, key, value if getattr(args, key) is None else getattr(args, key))
        sc = paper_scenario(args.case, args.fault, envelope=args.envelope, controller=args.controller,
                            u_max=args.u_max, current_amplitude=args.current, dt=args.dt, duration=args.duration)
        if record is not None and record.get("envelope"):  # the file's tuned envelope is what flies
            from .sim.scenario import with_envelope

            sc = with_envelope(sc, record["envelope"]["k"], record["envelope"]["tf"])
            args.envelope = f"tuned ({args.gains})"
        title = (f"{args.case} / {args.fault} / {args.controller} / envelope {args.envelope} / "
                 f"A = {args.current} m/s / u_max = {args.u_max} N")
    t0 = time.perf_counter()
    # one rollout per process: its compilation, not its run, is what the command waits for
    ro = jax.block_until_ready(simulate(sc, gains, metrics_only=True, optimise=False))
    wall = time.perf_counter() - t0
    summary = Summary.of(ro).row(0)
    if args.json:
        print(dumps(summary), end="")
    else:
        print(f"{title} / {sc.n_steps} steps ({wall:.2f} s incl. compile)")
        print(_format_summary(summary))
    return 0


def cmd_reproduce(args) -> int:
    from .output.drawing import Drawing, default_workers
    from .output.paper import write_paper
    from .output.records import prepare_output, pytree_to_dict, run_metadata, signature_defaults
    from .sim.scenario import paper_scenario
    from .studies.paper import RECORDED_CASES, SWEPT_CASES, run_paper

    prepare_output(args.out, args.force)
    from .control.gains import paper_gains

    other = {}
    if args.gains is not None:
        gains, record = _gains(args)
        if record.get("envelope"):
            raise ValueError(f"--gains: {args.gains} carries a tuned envelope (k, t_f); the reproduction flies the "
                             "paper's two envelope presets, so it cannot fly it (use simulate or montecarlo --gains)")
        if record.get("controller", "tsppc") != "tsppc":
            raise ValueError(f"--gains: {args.gains} holds {record['controller']!r} gains; the reproduction flies "
                             "TSPPC and PPC (fly a baseline with simulate or montecarlo --gains)")
        other[Path(args.gains).stem] = gains
    t0 = time.perf_counter()
    step = [0]

    def progress(message):
        step[0] += 1
        print(f"[{step[0]}/{1 + len(other)}] {message}  ({time.perf_counter() - t0:.1f} s)", flush=True)

    gains = paper_gains()
    workers = args.figure_workers if args.figure_workers is not None else default_workers()
    with Drawing(workers) as drawing:  # its workers start now and import while the rollouts compile and run
        result = run_paper(gains, duration=args.duration, dt=args.dt, save_every=args.save_every, other_gains=other,
                           progress=progress)
        config = run_metadata(
            "uasnn reproduce", out=str(args.out), duration=args.duration, dt=args.dt, save_every=args.save_every,
            paper_scenario_defaults=signature_defaults(paper_scenario), gains=pytree_to_dict(gains),
            other_gains={k: pytree_to_dict(v) for k, v in other.items()}, gains_file=args.gains,
            cases=[{"name": c.name, "case": c} for c in RECORDED_CASES + SWEPT_CASES])
        write_paper(result, args.out, config, force=args.force, drawing=drawing)
    print(f"wrote {args.out}/summary.md, summary.json, config.json and figures/ in {time.perf_counter() - t0:.1f} s")
    return 0


def cmd_montecarlo(args) -> int:
    import dataclasses

    import jax

    from .output.montecarlo import write_montecarlo
    from .output.records import load_spec, prepare_output, pytree_to_dict, run_metadata
    from .control import law_name
    from .studies.montecarlo import run_montecarlo

    from .sim.runner import is_writer

    writer = is_writer()  # under jax.distributed only process 0 writes
    if writer:
        prepare_output(args.out, args.force)
    spec = SPEC_PRESETS[args.spec] if args.spec in SPEC_PRESETS else load_spec(args.spec)
    overrides = {k: v for k, v in (("duration", args.duration), ("u_max", args.u_max)) if v is not None}
    spec = dataclasses.replace(spec, **overrides)
    if args.allow_unstable_gains and not args.gains:
        raise ValueError("--allow-unstable-gains: applies to a --gains file; the Table 4 gains satisfy (26)")
    flights = [_default_flight(c) for c in args.controller]
    records = []
    for path in args.gains or ():
        flight, record = _gains_flight(path, args.allow_unstable_gains)
        flights.append(flight)
        records.append(record)

    def progress(label, done, total, seconds):
        rate = done / seconds if seconds > 0 else float("nan")
        eta = (total - done) / rate if rate > 0 else float("nan")
        print(f"  {label}: {done}/{total} scenarios, {rate:.1f} scenarios/s, ETA {eta:.0f} s", flush=True)

    print(f"{len(flights)} flights × {args.n} scenarios × {spec.n_steps} steps, chunks of {args.chunk}", flush=True)
    result = run_montecarlo(args.n, args.seed, spec, flights, chunk_size=args.chunk, progress=progress,
                            resolve=args.resolve)
    config = run_metadata("uasnn montecarlo", n=args.n, seed=args.seed, chunk_size=args.chunk, resolve=args.resolve,
                          spec=spec.to_dict(), spec_file=args.spec, gains_files=args.gains or [], gains_records=records,
                          flights=[{"label": f.label, "controller": f.controller, "law": law_name(f.gains),
                                    "gains": pytree_to_dict(f.gains),
                                    "envelope": None if f.envelope is None else {"k": list(f.envelope[0]),
                                                                                 "tf": list(f.envelope[1])}}
                                   for f in flights])
    if not writer:
        print(f"process {jax.process_index()}: done; process 0 writes {args.out}")
        return 0
    stats = write_montecarlo(result, args.out, config, force=args.force)
    w = stats["within_budget_share"]
    print(f"within the thrust budget: {w['successes']}/{w['n']} draws")
    for label, st in stats["flights"].items():
        r, v = st["within_budget"]["success"], st["verdict_check"]
        print(f"{label}: within-budget success {r['rate']:.4f} [{r['interval_95'][0]:.4f}, {r['interval_95'][1]:.4f}], "
              f"{st['within_budget']['lost_after_fault_onset']} lost after a fault's onset; verdicts at dt/5: "
              f"{v['agree']}/{v['rerun']} agree ({result.wall_time_s[label]:.1f} s)")
    print(f"wrote {args.out}/: metrics.npz, summary.json, report.md, spec.json, config.json and 4 figures")
    return 0


def cmd_tune(args) -> int:
    from tuning.es import ESConfig
    from tuning.report import tune_study
    from tuning.train import TuneConfig

    if args.controller != "tsppc":
        _refuse_for_baseline(args)
    cfg = TuneConfig(iterations=args.iterations, batch=args.batch, heldout=args.heldout, seed=args.seed,
                     learning_rate=args.lr, duration=args.duration, mode=args.mode,
                     tune_envelope=args.tune_envelope, spec_preset=args.spec,
                     objective=args.objective or ("settling" if args.tune_envelope else "fault_tolerance"),
                     within_budget=not args.all_draws)
    if args.controller != "tsppc":
        from tuning.baselines import tune_baseline_study

        tune_baseline_study(args.controller, cfg, out=args.out, force=args.force, resolve=args.resolve)
        return 0
    tune_study(cfg, out=args.out, resume=args.resume, force=args.force, es=ESConfig(population=args.es_population,
                                                                                     seed=args.seed),
               baseline=not args.no_baseline, resolve=args.resolve)
    return 0


# the options of `uasnn tune` that are TSPPC's own: the baselines have no envelope of their own, no ES
# comparison, no forward-mode run and no checkpoint to resume
TSPPC_TUNE_OPTIONS = {"tune_envelope": ("--tune-envelope", False), "mode": ("--mode", "reverse"),
                      "resume": ("--resume", False), "no_baseline": ("--no-baseline", False),
                      "es_population": ("--es-population", 8)}


def _refuse_for_baseline(args):
    for name, (flag, default) in TSPPC_TUNE_OPTIONS.items():
        if getattr(args, name) != default:
            raise ValueError(f"{flag}: applies to --controller tsppc only, not to {args.controller}")


def _falsify_flight(args):
    """The flight a search attacks: ``--controller`` at its default gains, or a ``--gains`` file's law
    (never both: a file names its own law)."""
    if args.gains is None:
        if args.allow_unstable_gains:
            raise ValueError("--allow-unstable-gains: applies to a --gains file; the Table 4 gains satisfy (26)")
        return _default_flight(args.controller)
    if args.controller != "tsppc":
        raise ValueError(f"--controller {args.controller}: a --gains file names its own law; give one or the other")
    flight, record = _gains_flight(args.gains, args.allow_unstable_gains)
    if flight.envelope is not None:
        raise ValueError(f"--gains: {args.gains} carries a tuned envelope; falsify flies the spec's envelope")
    return flight


def cmd_falsify(args) -> int:
    from .output.falsify import write_falsification
    from .output.records import load_spec, prepare_output, run_metadata
    from .studies.falsify import run_falsification

    spec = SPEC_PRESETS[args.spec] if args.spec in SPEC_PRESETS else load_spec(args.spec)
    flight = _falsify_flight(args)
    prepare_output(args.out, args.force)
    metadata = run_metadata("uasnn falsify", label=flight.label, gains_file=args.gains, margin=args.margin,
                            seeds=args.seeds, starts=args.starts, descent=args.descent, refine=args.refine,
                            iterations=args.iterations, pool=args.pool, spec=spec.to_dict())
    result = run_falsification(flight, spec, args.seeds, args.starts, args.descent, args.refine, args.iterations,
                               args.margin, cmaes=args.cmaes, pool=args.pool, log=lambda text: print(text, flush=True))
    write_falsification(result, args.out, flight.label, metadata)
    for method, m in result["summary"].items():
        print(f"{method}: {m['falsified']}/{m['seeds']} seeds falsified, {m['counterexamples']} counterexamples "
              f"({m['distinct']} distinct)")
    print(f"wrote {args.out}/: report.md, summary.json, runs.json, counterexamples.json, config.json")
    return 0


def cmd_frontier(args) -> int:
    from .output.falsify import write_frontier
    from .output.records import load_spec, prepare_output, run_metadata
    from .studies.falsify import run_frontier

    spec = SPEC_PRESETS[args.spec] if args.spec in SPEC_PRESETS else load_spec(args.spec)
    if not args.low < args.high:
        raise ValueError(f"--low {args.low:g}: must be below --high {args.high:g}")
    if not args.tolerance > 0:
        raise ValueError(f"--tolerance: must be > 0, got {args.tolerance:g}")
    flights = [_default_flight(c) for c in args.controller]
    for path in args.gains or ():
        flight, _ = _gains_flight(path, args.allow_unstable_gains)
        if flight.envelope is not None:
            raise ValueError(f"--gains: {path} carries a tuned envelope; the frontier flies the spec's envelope")
        flights.append(flight)
    if args.allow_unstable_gains and not args.gains:
        raise ValueError("--allow-unstable-gains: applies to a --gains file; the Table 4 gains satisfy (26)")
    from .studies.montecarlo import check_flight_labels

    check_flight_labels(flights)
    prepare_output(args.out, args.force)
    metadata = run_metadata("uasnn frontier", flights=[f.label for f in flights], gains_files=args.gains,
                            fault_types=list(args.fault_types), low=args.low, high=args.high, probes=args.probes,
                            tolerance=args.tolerance, seeds=args.seeds, starts=args.starts, descent=args.descent,
                            refine=args.refine, iterations=args.iterations, pool=args.pool, spec=spec.to_dict())
    result = run_frontier(flights, spec, tuple(args.fault_types), args.low, args.high, args.probes, args.tolerance,
                          args.seeds, args.starts, args.descent, args.refine, args.iterations, args.pool,
                          log=lambda text: print(text, flush=True))
    write_frontier(result, args.out, metadata)
    for r in result["frontiers"]:
        found = "none found" if r["found"] is None else f"found at margin {r['found']:+.4f}"
        above = "" if r["none_found_above"] is None else f", none found above {r['none_found_above']:+.4f}"
        print(f"{r['label']} / {r['fault_type']}: {found}{above}")
    print(f"wrote {args.out}/: report.md, frontier.json, counterexamples.json, frontier.png, config.json")
    return 0


def _fault_types(text):
    """--fault-types: comma-separated fault types other than none."""
    from .physics.thrusters import FAULT_TYPES

    names = [t.strip() for t in text.split(",") if t.strip()]
    bad = [t for t in names if t not in FAULT_TYPES[1:]]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"must be one or more of {', '.join(FAULT_TYPES[1:])}, got {text!r}")
    return tuple(dict.fromkeys(names))


def cmd_minimax(args) -> int:
    from tuning.minimax import EVAL_BUDGET, OBJECTIVE, MinimaxConfig, minimax_study
    from tuning.train import TuneConfig

    adversary = args.adversary or MinimaxConfig().adversary
    unused = ("starts", "descent", "refine", "iterations") if adversary == "random-floor" else ("draws",)
    given = [f"--{k}" for k in unused if getattr(args, k) is not None]
    if given:
        raise ValueError(f"{', '.join(given)}: do nothing with --adversary {adversary}")
    if (args.tuner or MinimaxConfig().tuner) == "gradient" and args.sigma is not None:
        raise ValueError("--sigma: does nothing with --tuner gradient")
    cfg = TuneConfig(batch=args.batch, heldout=args.heldout, seed=args.seed, spec_preset=args.spec,
                     duration=args.duration, objective=args.objective or OBJECTIVE)
    fields = ("rounds", "steps", "tuner", "sigma", "learning_rate", "adversary", "margin", "pool", "draws", "starts",
              "descent", "refine", "iterations")
    mm = MinimaxConfig(**{k: getattr(args, k) for k in fields if getattr(args, k) is not None})
    minimax_study(cfg, mm, args.out, args.start, eval_seeds=args.eval_seeds,
                  eval_budget=args.eval_budget or EVAL_BUDGET, force=args.force, log=lambda text: print(text, flush=True))
    print(f"wrote {args.out}/: minimax_gains.json, report.md, minimax.json, history.csv, config.json")
    return 0


def cmd_best_of_many(args) -> int:
    from tuning.best_of_many import run_best_of_many

    run_best_of_many(args.source, args.out, per_centre=args.sets, force=args.force, seed=args.seed,
                     extra_gains=args.gains)
    return 0


def _int_at_least(lowest, what):
    """An argparse type: an integer ≥ ``lowest`` (``what`` names it in the message)."""
    def parse(text):
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
        if value < lowest:
            raise argparse.ArgumentTypeError(f"must be {what}, got {value}")
        return value
    return parse


_non_negative_int = _int_at_least(0, "an integer ≥ 0")
_positive_int = _int_at_least(1, "a positive integer")


def _add_common(p, out=None, float32=True):
    """--out and --force (with a result folder), and --float32 where a command offers it: the searches
    for counterexamples run in float64 only, since near the thrust budget float32 rollouts lose draws
    that float64 keeps (docs/falsify.md, "Precision")."""
    if out is not None:
        p.add_argument("--out", default=out, help=f"result folder (default {out})")
        p.add_argument("--force", action="store_true", help="replace an existing non-empty result folder")
    if float32:
        p.add_argument("--float32", action="store_true", help="run in float32 (default float64)")


GAINS_HELP = "a gains file (the tuned_gains.json that `uasnn tune` writes)"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="uasnn", description=__doc__.split("\n\n")[0],
                                epilog="exit codes: 0 ok, 2 bad value or input file, 3 OS error, 130 interrupted")
    sub = p.add_subparsers(dest="command", required=True)
    for add in (_simulate_parser, _reproduce_parser, _montecarlo_parser, _tune_parser, _falsify_parser,
                _minimax_parser, _best_of_many_parser):
        add(sub)
    return p


# simulate's paper-case options and their defaults (None in the parser: a replayed --scenario refuses them)
PAPER_CASE = {"case": "straight", "fault": "incipient", "envelope": "table3", "current": DEFAULT_CURRENT,
              "u_max": U_MAX, "dt": DT, "duration": DURATION}


def _simulate_parser(sub):
    s = sub.add_parser("simulate", help="run one paper case, or replay a scenario file, and print its summary")
    s.add_argument("--case", choices=list(PAPER_TRAJECTORIES), help="desired trajectory (38)/(39) (default straight)")
    s.add_argument("--fault", choices=list(PAPER_FAULT_PARAMETERS),
                   help="thruster-1 fault profile (35)–(37) (default incipient)")
    s.add_argument("--envelope", choices=list(ENVELOPE_PRESETS), help="envelope preset (t_f) (default table3)")
    s.add_argument("--controller", default="tsppc", choices=list(CONTROLLERS),
                   help="; ".join(f"{k}: {v.description}" for k, v in CONTROLLERS.items()))
    s.add_argument("--current", type=float,
                   help=f"current amplitude A in m/s (default {DEFAULT_CURRENT}, within the thrust budget; "
                        "the paper's literal 2.0 is not)")
    s.add_argument("--u-max", type=float, help=f"thrust limit per thruster in N (default {U_MAX:g})")
    s.add_argument("--dt", type=float, help=f"RK4 step in s (default {DT})")
    s.add_argument("--duration", type=float, help=f"horizon in s (default {DURATION:g})")
    s.add_argument("--scenario", help="replay a scenario file instead of a paper case: a JSON object with 'spec' "
                                      "and 'draw', or uasnn falsify's counterexamples.json")
    s.add_argument("--index", type=_non_negative_int,
                   help="which counterexample of a --scenario file with several")
    s.add_argument("--gains", help=GAINS_HELP + " (default: Table 4)")
    s.add_argument("--allow-unstable-gains", action="store_true",
                   help="accept a gains file that breaks the static conditions of (26)")
    s.add_argument("--json", action="store_true", help="print the summary as JSON")
    _add_common(s)
    s.set_defaults(func=cmd_simulate)


def _reproduce_parser(sub):
    r = sub.add_parser("reproduce", help="rerun the paper's Section V: figures, summary.md/json")
    r.add_argument("--duration", type=float, default=DURATION, help=f"horizon per rollout in s (default {DURATION:g})")
    r.add_argument("--dt", type=float, default=DT, help=f"RK4 step in s (default {DT})")
    r.add_argument("--save-every", type=_positive_int, default=10, help="record every k-th step for the figures")
    r.add_argument("--gains", help=GAINS_HELP + "; its claims are added as a column beside Table 4's")
    r.add_argument("--allow-unstable-gains", action="store_true",
                   help="accept a gains file that breaks the static conditions of (26)")
    r.add_argument("--figure-workers", type=_non_negative_int, default=None,
                   help="processes drawing the figures beside this one (default: one per core beyond this one's, "
                        "output.drawing.default_workers; 0 draws them all here)")
    _add_common(r, "results/paper")
    r.set_defaults(func=cmd_reproduce)


def _montecarlo_parser(sub):
    m = sub.add_parser("montecarlo", help="sampled faults, model error, currents: success rates")
    m.add_argument("--n", type=_positive_int, default=8192, help="scenarios per flight (default 8192)")
    m.add_argument("--seed", type=_seed, default=0, help="PRNG seed of the draws (default 0)")
    m.add_argument("--controller", default=("tsppc", "ppc"), type=_controllers,
                   help="controllers flown at their default gains, comma-separated: the TSPPC/PPC variants "
                        f"({', '.join(CONTROLLERS)}) at Table 4's, the baselines ({', '.join(BASELINES)}) at their "
                        "untuned defaults; both = tsppc,ppc (the default)")
    m.add_argument("--spec", default="fault_tolerance",
                   help="sampler ranges: a preset (fault_tolerance, wide) or a JSON/TOML file of SamplerSpec fields, "
                        "e.g. a result folder's spec.json (default fault_tolerance)")
    m.add_argument("--resolve", type=_non_negative_int, default=1024,
                   help="boundary draws per flight rerun at dt/5 to check the verdicts (default 1024; all if fewer)")
    m.add_argument("--gains", action="append", help=GAINS_HELP + " (or `uasnn tune --controller pid|smc`), "
                   "flown by its law as an extra flight on the same draws; repeat for several")
    m.add_argument("--allow-unstable-gains", action="store_true",
                   help="accept a gains file that breaks the static conditions of (26)")
    m.add_argument("--chunk", type=_positive_int, default=CHUNK_SIZE,
                   help=f"scenarios per device in each compiled chunk, split over the devices (default {CHUNK_SIZE})")
    m.add_argument("--duration", type=float, help="override the spec's horizon in s")
    m.add_argument("--u-max", type=float, help="override the spec's thrust limit in N")
    m.add_argument("--coordinator", default=os.environ.get("UASNN_COORDINATOR"),
                   help="host:port of process 0, to run over several processes or machines (jax.distributed; "
                        "env UASNN_COORDINATOR)")
    m.add_argument("--num-processes", type=_positive_int, default=os.environ.get("UASNN_NUM_PROCESSES"),
                   help="number of processes with --coordinator (env UASNN_NUM_PROCESSES)")
    m.add_argument("--process-id", type=_non_negative_int, default=os.environ.get("UASNN_PROCESS_ID"),
                   help="this process's id in [0, num-processes) with --coordinator (env UASNN_PROCESS_ID)")
    _add_common(m, "results/mc")
    m.set_defaults(func=cmd_montecarlo)


def _tune_parser(sub):
    from tuning.objective import OBJECTIVES  # the CLI sits on top of the library and of tuning/

    t = sub.add_parser("tune", help="gradient gain tuning under the Lyapunov conditions (26)")
    t.add_argument("--controller", default="tsppc", choices=["tsppc", *BASELINES],
                   help="the law tuned: tsppc (under (26)), or a baseline (pid, smc: positive gains on the log "
                        "scale, the same objective and draws; write to their own --out)")
    t.add_argument("--iterations", type=_positive_int, default=200, help="optimiser iterations (default 200)")
    t.add_argument("--batch", type=_positive_int, default=32, help="training scenarios per iteration (default 32)")
    t.add_argument("--heldout", type=_positive_int, default=4096,
                   help="held-out draws, within the thrust budget unless --all-draws (default 4096)")
    t.add_argument("--objective", default=None, choices=sorted(OBJECTIVES),
                   help="fault_tolerance (with the after-onset barrier), band_tolerance (that barrier on the "
                        "distance to the nearer bound), tracking (the earlier objective) or settling "
                        "(fault_tolerance and the error settled within 20 s); default settling with "
                        "--tune-envelope, fault_tolerance otherwise")
    t.add_argument("--spec", default="fault_tolerance", choices=sorted(SPEC_PRESETS),
                   help="sampler preset of the training and held-out draws (default fault_tolerance)")
    t.add_argument("--all-draws", action="store_true", help="train and evaluate on all draws, not only within budget")
    t.add_argument("--no-baseline", action="store_true", help="skip the gradient-free (ES) baseline")
    t.add_argument("--es-population", type=_positive_int, default=8, help="ES perturbations per iteration (default 8)")
    t.add_argument("--resolve", type=_non_negative_int, default=256,
                   help="held-out boundary draws per flight rerun at dt/5 (default 256)")
    t.add_argument("--seed", type=_seed, default=0, help="PRNG seed (default 0)")
    t.add_argument("--lr", type=float, default=0.05, help="peak learning rate of Adam (default 0.05)")
    t.add_argument("--duration", type=float, default=DURATION, help=f"horizon per rollout in s (default {DURATION:g})")
    t.add_argument("--mode", default="reverse", choices=["reverse", "forward"], help="autodiff mode of the gradient")
    t.add_argument("--tune-envelope", action="store_true", help="also train k and t_f of (5)")
    t.add_argument("--resume", action="store_true", help="continue from the checkpoint in --out")
    _add_common(t, "results/tuning")
    t.set_defaults(func=cmd_tune)


def _gradient_arguments(p, starts, refine, iterations):
    """The gradient method's sizes (``studies.falsify.gradient_search``), per seed."""
    p.add_argument("--starts", type=_positive_int, default=starts,
                   help=f"draws moved down the budget margin's gradient and flown (default {starts})")
    p.add_argument("--descent", type=_non_negative_int, default=3,
                   help="line searches down the margin's gradient per start (default 3)")
    p.add_argument("--refine", type=_non_negative_int, default=refine,
                   help=f"nearest misses moved up the robustness's gradient (default {refine}; 0 with --iterations 0)")
    p.add_argument("--iterations", type=_non_negative_int, default=iterations,
                   help=f"ascent iterations of the nearest misses (default {iterations})")


def _falsify_parser(sub):
    f = sub.add_parser("falsify", help="search for the fault that breaks the controller within the thrust budget")
    f.add_argument("--controller", default="tsppc", choices=[*CONTROLLERS, *BASELINES],
                   help="the controller attacked at its default gains (Table 4's for the TSPPC/PPC variants)")
    f.add_argument("--gains", help=GAINS_HELP + " (any law, in place of --controller)")
    f.add_argument("--allow-unstable-gains", action="store_true",
                   help="accept a gains file that breaks the static conditions of (26)")
    f.add_argument("--spec", default="fault_tolerance",
                   help="sampler ranges searched: a preset or a JSON/TOML file of SamplerSpec fields")
    f.add_argument("--margin", type=float, default=0.0, help="required thrust-budget margin (docs/model.md §10)")
    f.add_argument("--seeds", type=_positive_int, default=3, help="independent searches per method (default 3)")
    _gradient_arguments(f, starts=256, refine=16, iterations=4)
    f.add_argument("--pool", type=_positive_int, default=1,
                   help="screen the starts from this many times as many draws for the smallest margin, and add "
                        "random search over the same screening (default 1: no screening)")
    f.add_argument("--cmaes", action="store_true",
                   help="also run CMA-ES at the same cost (needs the falsify extra: pip install -e '.[falsify]')")
    _add_common(f, "results/falsify", float32=False)
    f.set_defaults(func=cmd_falsify)

    fr = sub.add_parser("frontier", help="the largest budget margin at which a search breaks each controller, "
                                         "per fault type (bisection over falsify's --margin)")
    fr.add_argument("--controller", default=("tsppc", "ppc"), type=_controllers,
                    help="controllers at their default gains, comma-separated (default tsppc,ppc)")
    fr.add_argument("--gains", action="append", help=GAINS_HELP + "; repeat for several")
    fr.add_argument("--allow-unstable-gains", action="store_true",
                    help="accept a gains file that breaks the static conditions of (26)")
    fr.add_argument("--spec", default="fault_tolerance",
                    help="sampler ranges searched: a preset or a JSON/TOML file of SamplerSpec fields")
    fr.add_argument("--fault-types", type=_fault_types, default=("incipient", "intermittent", "abrupt"),
                    help="comma-separated (default incipient,intermittent,abrupt)")
    fr.add_argument("--low", type=float, default=-0.4, help="lowest margin probed (default -0.4)")
    fr.add_argument("--high", type=float, default=0.1, help="highest margin probed (default 0.1)")
    fr.add_argument("--probes", type=_positive_int, default=5, help="searches per flight and fault type (default 5)")
    fr.add_argument("--tolerance", type=float, default=0.02, help="stop when the bracket is this narrow (default 0.02)")
    fr.add_argument("--seeds", type=_positive_int, default=1, help="seeds per probe and method (default 1)")
    _gradient_arguments(fr, starts=64, refine=8, iterations=2)
    fr.add_argument("--pool", type=_positive_int, default=1, help="as falsify's --pool (default 1)")
    _add_common(fr, "results/frontier", float32=False)
    fr.set_defaults(func=cmd_frontier)


def _minimax_parser(sub):
    from tuning.objective import OBJECTIVES

    # defaults None: ``tuning.minimax.MinimaxConfig``'s own and ``tuning.minimax.OBJECTIVE``
    x = sub.add_parser("minimax", help="tune TSPPC's gains against the falsifier (rounds of search and tuning)")
    x.add_argument("--start", default="results/tuning/tuned_gains.json",
                   help="the TSPPC gains file to start from (default results/tuning/tuned_gains.json)")
    x.add_argument("--rounds", type=_positive_int, help="adversary/tuner rounds (default 8)")
    x.add_argument("--steps", type=_positive_int, help="tuner steps per round (default 10)")
    x.add_argument("--adversary", choices=["gradient", "random-floor"],
                   help="the falsifier's method in the rounds (default gradient)")
    x.add_argument("--tuner", choices=["es", "gradient"],
                   help="the direction of a tuner step: es (the loss smoothed at --sigma) or gradient (default es)")
    x.add_argument("--sigma", type=float, help="es: perturbation scale in raw-parameter units (default 0.1)")
    x.add_argument("--learning-rate", type=float, help="the tuner's Adam rate (default 0.02)")
    x.add_argument("--objective", choices=sorted(OBJECTIVES),
                   help="the tuner's objective (default band_tolerance: the after-onset barrier on the falsifier's "
                        "robustness, the distance to the nearer bound)")
    x.add_argument("--margin", type=float, help="the adversary's required budget margin (default 0)")
    x.add_argument("--pool", type=_positive_int, help="the floor screening, as falsify's --pool (default 16)")
    x.add_argument("--draws", type=_positive_int, help="random-floor: screened draws flown per round (default 256)")
    x.add_argument("--starts", type=_positive_int, help="gradient: floor draws per round (default 256)")
    x.add_argument("--descent", type=_positive_int, help="gradient: line searches down the margin (default 3)")
    x.add_argument("--refine", type=_positive_int, help="gradient: nearest misses moved up R̃ (default 16)")
    x.add_argument("--iterations", type=_positive_int, help="gradient: ascent iterations per round (default 4)")
    x.add_argument("--batch", type=_positive_int, default=8, help="fresh training draws per step (default 8)")
    x.add_argument("--eval-seeds", type=_positive_int, default=10,
                   help="random-floor seeds against every gain set afterwards, on the same draws (default 10)")
    x.add_argument("--eval-budget", type=_positive_int,
                   help="screened draws per evaluation seed (default 782, results/falsify_floor's budget)")
    x.add_argument("--heldout", type=_positive_int, default=4096, help="held-out within-budget draws (default 4096)")
    x.add_argument("--seed", type=_seed, default=0, help="PRNG seed of the training draws (default 0)")
    x.add_argument("--spec", default="fault_tolerance", choices=list(SPEC_PRESETS), help="sampler preset")
    x.add_argument("--duration", type=float, default=100.0, help="horizon in s (default 100)")
    _add_common(x, "results/minimax", float32=False)
    x.set_defaults(func=cmd_minimax)


def _best_of_many_parser(sub):
    b = sub.add_parser("best-of-many", help="fly the draws a Monte Carlo study lost after a fault's onset, or a "
                                            "falsification's counterexamples, with many gain sets: the gains' fault "
                                            "or the draw's?")
    b.add_argument("--from", dest="source", required=True,
                   help="a `uasnn montecarlo` result folder (its spec.json, config.json and metrics.npz) or a "
                        "`uasnn falsify` one (its counterexamples.json and config.json)")
    b.add_argument("--gains", action="append", default=[], metavar="FILE",
                   help="a TSPPC gains file flown as a further centre (repeat for several)")
    b.add_argument("--sets", type=_positive_int, default=1024,
                   help="random gain sets around each centre: the folder's TSPPC gain sets and each --gains "
                        "(default 1024)")
    b.add_argument("--seed", type=_seed, default=0, help="PRNG seed of the gain sets (default 0)")
    _add_common(b, "results/best_of_many", float32=False)
    b.set_defaults(func=cmd_best_of_many)


def main(argv=None) -> int:
    from .runtime import configure_compilation_cache, interrupt_requested, record_interrupts

    record_interrupts()  # (``import uasnn_jax`` has set XLA's flags: every core, loop fusion)
    configure_compilation_cache()  # compiled programs persist across runs (UASNN_COMPILATION_CACHE=off: not)
    parser = build_parser()
    args = parser.parse_args(argv)
    prefix = f"uasnn {args.command}: error:"
    try:
        distributed = [f"--{name.replace('_', '-')}" for name in ("num_processes", "process_id")
                       if getattr(args, name, None) is not None]
        if distributed and not getattr(args, "coordinator", None):
            raise ValueError(f"{distributed[0]}: runs over several processes only with --coordinator host:port "
                             "(or UASNN_COORDINATOR); without it the run is one process")
        if getattr(args, "coordinator", None):
            from .runtime import initialize_distributed

            if args.num_processes is None or args.process_id is None:
                raise ValueError("--coordinator needs --num-processes and --process-id (or UASNN_NUM_PROCESSES and "
                                 "UASNN_PROCESS_ID)")
            initialize_distributed(args.coordinator, int(args.num_processes), int(args.process_id))
        _enable_precision(args)
        code = args.func(args)
        if interrupt_requested():  # a SIGINT that native code swallowed: the command did not finish as asked
            raise KeyboardInterrupt
        return code
    except ValueError as exc:  # bad values and bad input files
        print(f"{prefix} {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as exc:
        where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
        print(f"{prefix} {exc.strerror or exc}{where}", file=sys.stderr)
        return EXIT_OS_ERROR
    except KeyboardInterrupt:
        print(f"uasnn {args.command}: interrupted; no partial result was written", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        from .output.records import release_output

        release_output()  # the --out folder this command claimed, whatever happened


def run() -> None:
    """The console entry point (``uasnn``, ``python -m uasnn_jax``): ``main``'s exit code. After an
    interruption the process ends at once (``os._exit``, the streams flushed): the temporary result
    folder is already gone, and finalising the interpreter while XLA's worker threads still run the
    interrupted computations can crash it (a segmentation fault instead of exit code 130)."""
    code = main()
    if code == EXIT_INTERRUPTED:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":
    run()
