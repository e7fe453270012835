"""Results are never lost or mislabelled: checks that hold under jit, atomic result folders, one
error path in the CLI, an honest --resume."""

import json
import math
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import uasnn_jax as u
from helpers import GAINS, SHORT, short_scenario
from uasnn_jax.cli import main
from uasnn_jax.output.records import result_folder

# --- checks inside the trace ------------------------------------------------------------------

_flown = jax.jit(jax.vmap(lambda sc, g: u.simulate(sc, g, metrics_only=True)))  # validation cannot run here
CHECKED = 1.0  # s: the in-trace checks act at t = 0; under vmap every sub-stepping level runs, so keep it short


def _bad_cases(rng, n):
    """n (scenario, gains, what) triples, each with one random field set to a random bad value."""
    good = short_scenario("straight", "abrupt", duration=CHECKED)
    eta_d0 = np.asarray(good.eta0) - np.asarray(u.sim.PAPER_INITIAL_ERROR)
    cases = []
    for _ in range(n):
        sc, g = good, GAINS
        kind = rng.integers(5)
        if kind == 0:  # a gain: zero, negative, NaN or infinite (K₄ may be 0, not negative)
            name = ("lam", "P", "K1", "K2", "K3", "K4")[rng.integers(6)]
            value = float(rng.choice([0.0, -0.3, math.nan, math.inf] if name != "K4" else [-0.3, math.nan, math.inf]))
            g = u.replace(GAINS, **{name: getattr(GAINS, name).at[rng.integers(6)].set(value)})
            what = f"gains.{name} = {value}"
        elif kind == 1:  # dt ≤ 0 or not finite
            value = float(rng.choice([0.0, -0.01, math.nan, math.inf]))
            sc, what = u.replace(good, dt=jnp.asarray(value)), f"dt = {value}"
        elif kind == 2:  # the start outside or on the band (|e(0)| ≥ ρ₀), or e(0) = 0 with δ = 0
            axis = int(rng.integers(6)) if rng.random() < 0.5 else 0
            factor = float(rng.choice([1.0, 1.3, -1.3, 0.0]))
            eta0 = good.eta0.at[axis].set(eta_d0[axis] + factor * 1.8 * (1 if axis >= 3 else -1))  # e(0)'s sign
            sc, what = u.replace(good, eta0=eta0), f"e(0)[{axis}] = {factor}·ρ₀"
        elif kind == 3:  # a non-finite start
            field = ("eta0", "nu0")[rng.integers(2)]
            value = getattr(good, field).at[rng.integers(6)].set(float(rng.choice([math.nan, math.inf])))
            sc, what = u.replace(good, **{field: value}), f"{field} not finite"
        else:  # dt non-finite together with a bad gain
            sc = u.replace(good, dt=jnp.asarray(math.nan))
            g = u.replace(GAINS, K2=GAINS.K2.at[0].set(-1.0))
            what = "dt = nan and K2 < 0"
        cases.append((sc, g, what))
    return cases


@pytest.mark.slow  # a fuzz; the named bounds are test_validation's, the held state under jit is tested below
def test_random_bad_inputs_give_an_error_or_an_invalid_flag_never_a_nan():
    """A few hundred random bad inputs: eagerly each is a ValueError naming a field; under jit and
    vmap (where no eager check runs) each rollout is flagged invalid, ends at t = 0 and holds a
    finite state — never a NaN, never an unflagged answer."""
    rng = np.random.default_rng(0)
    cases = _bad_cases(rng, 240)
    for sc, g, what in cases[:60]:  # eager: the message names the field
        with pytest.raises(ValueError, match=r"gains\.|dt|initial error|non-finite|eta0|nu0"):
            u.simulate(sc, g, metrics_only=True)
    good = short_scenario("straight", "abrupt", duration=CHECKED)
    scenarios = u.stack_scenarios([good] + [c[0] for c in cases])
    gains = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), GAINS, *[c[1] for c in cases])
    ro = _flown(scenarios, gains)
    st, m = ro.status, ro.metrics
    assert not bool(st.invalid[0]) and bool(st.alive[0])  # the good one beside them is untouched
    reference = u.simulate(good, GAINS, metrics_only=True).metrics
    np.testing.assert_allclose(np.asarray(m.int_e2[0]), np.asarray(reference.int_e2), rtol=1e-12)
    flagged = np.asarray(st.invalid[1:])
    assert flagged.all(), [c[2] for c, f in zip(cases, flagged) if not f]
    assert np.all(np.asarray(st.t_end[1:]) == 0.0) and not np.asarray(st.alive[1:]).any()
    assert np.all(np.asarray(m.n_valid[1:]) == 0)
    for path, leaf in jax.tree_util.tree_leaves_with_path((m, st)):
        assert not np.isnan(np.asarray(leaf, float)).any(), jax.tree_util.keystr(path)
    assert not u.Summary.of(ro).success[1:].any()


def test_invalid_rollout_records_the_held_state_from_step_zero():
    """NaN gains under jit: the trace is the held (finite) state, flagged, from step 0 on."""
    sc = short_scenario("straight", "abrupt")
    nan_gains = u.replace(GAINS, P=GAINS.P.at[1].set(jnp.nan))
    ro = jax.jit(lambda s, g: u.simulate(s, g, save_every=100))(sc, nan_gains)
    assert bool(ro.status.invalid) and float(ro.status.t_end) == 0.0
    for path, leaf in jax.tree_util.tree_leaves_with_path(ro.trace):
        assert np.all(np.isfinite(np.asarray(leaf, float))), jax.tree_util.keystr(path)
    assert not np.asarray(ro.trace.alive).any()
    eta = np.asarray(ro.trace.eta)
    assert np.all(eta == eta[0])


# --- result folders and the CLI ---------------------------------------------------------------

def _snapshot(folder):
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_result_folder_is_atomic_and_interruptions_leave_nothing(tmp_path):
    target = tmp_path / "out"
    with result_folder(target) as tmp:
        (tmp / "a.txt").write_text("first")
    before = _snapshot(target)
    for error in (RuntimeError("disk full at the last write"), KeyboardInterrupt()):
        with pytest.raises(type(error)):
            with result_folder(target, force=True) as tmp:
                (tmp / "a.txt").write_text("second")
                raise error
        assert _snapshot(target) == before  # the old results, byte for byte
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no temporary folder left behind
    with result_folder(target, force=True) as tmp:
        (tmp / "b.txt").write_text("third")
    assert sorted(p.name for p in target.iterdir()) == ["b.txt"]


def test_cli_failures_are_one_line_and_keep_previous_results(tmp_path, capsys):
    out = tmp_path / "mc"
    out.mkdir()
    (out / "metrics.npz").write_bytes(b"previous results")
    before = _snapshot(out)

    def fails(argv, code, pattern):
        assert main(argv) == code
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "Traceback" not in err, err
        assert pattern in err, err
        return err

    fails(["montecarlo", "--n", "4", "--out", str(out)], 2, "already holds results")
    (tmp_path / "file").write_text("x")
    fails(["montecarlo", "--n", "4", "--out", str(tmp_path / "file" / "mc")], 2, "is a file, not a folder")
    fails(["montecarlo", "--n", "4", "--out", "/proc/uasnn-test/mc"], 2, "cannot write in /proc/uasnn-test")
    bad = tmp_path / "bad.json"
    bad.write_text('{"gains": [1, 2')
    fails(["simulate", "--gains", str(bad), "--duration", "1"], 2, f"gains file {bad}: not valid JSON")
    fails(["simulate", "--gains", str(tmp_path / "none.json")], 2, "cannot read")
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps({"severty": [0.1, 0.5]}))
    fails(["montecarlo", "--n", "4", "--spec", str(spec), "--out", str(tmp_path / "x")], 2, "unknown SamplerSpec field")
    fails(["simulate", "--duration", "2.015"], 2, "not a whole number of steps")
    fails(["simulate", "--duration", "1e12"], 2, "above the limit")
    fails(["simulate", "--dt", "1.0", "--duration", "10"], 2, "makes RK4 unstable at the start")
    assert _snapshot(out) == before


def test_ctrl_c_through_the_cli_keeps_previous_results(tmp_path):
    """SIGINT in the middle of a run: exit code 130, one line on stderr, the previous results
    byte for byte, no temporary folder beside them."""
    import signal

    out = tmp_path / "mc"
    out.mkdir()
    (out / "metrics.npz").write_bytes(b"previous results")
    before = _snapshot(out)
    # Python's KeyboardInterrupt handler set in the child: a test run started in the background of a
    # non-interactive shell inherits SIGINT ignored, and Python then installs none (the CLI keeps an
    # ignored SIGINT ignored)
    entry = "import signal; signal.signal(signal.SIGINT, signal.default_int_handler); from uasnn_jax.cli import run; run()"
    proc = subprocess.Popen([sys.executable, "-c", entry, "montecarlo", "--n", "64", "--duration", "20",
                             "--out", str(out), "--force"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert "flights" in proc.stdout.readline()  # running: the spec is read, the draws are being flown
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err
    lines = [line for line in err.strip().splitlines() if "Warning" not in line and line.strip()]
    assert lines == ["uasnn montecarlo: interrupted; no partial result was written"], err
    assert _snapshot(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mc"]


def test_an_interrupt_that_native_code_swallowed_still_keeps_previous_results(tmp_path):
    """A SIGINT whose KeyboardInterrupt is caught on its way (as JAX's callbacks and worker threads
    can drop it) still keeps the result folder from being committed: the handler of
    ``runtime.record_interrupts`` remembers it. In a child process (the flag is process-wide)."""
    import textwrap

    script = textwrap.dedent(f"""
        import os, signal
        from uasnn_jax.runtime import interrupt_requested, record_interrupts
        from uasnn_jax.output import result_folder
        signal.signal(signal.SIGINT, signal.default_int_handler)
        assert record_interrupts() and not interrupt_requested()
        try:
            with result_folder({str(tmp_path / "out")!r}, force=True) as tmp:
                try:
                    os.kill(os.getpid(), signal.SIGINT)
                except KeyboardInterrupt:
                    pass  # swallowed, as native code may
                (tmp / "metrics.npz").write_bytes(b"partial")
        except KeyboardInterrupt:
            print("refused", interrupt_requested())
    """)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "metrics.npz").write_bytes(b"previous results")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.stdout.split() == ["refused", "True"], done.stderr
    assert (tmp_path / "out" / "metrics.npz").read_bytes() == b"previous results"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_gains_file_round_trip_and_cli(tmp_path, capsys):
    from uasnn_jax.output import load_gains, save_gains

    gains = u.make_gains(K2=1.1, lam=[0.2, 0.3, 0.4, 0.5, 0.6, 0.7])
    path = tmp_path / "tuned_gains.json"
    save_gains(path, gains, seed=3, command="test")
    back, record = load_gains(path)
    for name in ("lam", "P", "K1", "K2", "K3", "K4"):
        np.testing.assert_array_equal(np.asarray(getattr(back, name)), np.asarray(getattr(gains, name)))
    assert record["version"] == 1 and record["provenance"]["seed"] == 3
    record["gains"]["K3"] = [0.6] * 5 + [-1.0]
    path.write_text(json.dumps(record))
    with pytest.raises(ValueError, match=r"gains file .*gains.K3 \(axis psi\).*> 0"):
        load_gains(path)
    save_gains(path, gains)
    assert main(["simulate", "--gains", str(path), "--duration", str(SHORT), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    direct = u.Summary.of(u.simulate(short_scenario("straight", "incipient"), gains, metrics_only=True)).row()
    assert s["int_e2"] == pytest.approx(direct["int_e2"], rel=1e-12)


def test_resume_refuses_what_it_cannot_continue(tmp_path, capsys):
    """No checkpoint, a corrupt or truncated file, another configuration, a finished run: one line
    each, exit code 2, before any training."""
    from tuning.objective import ObjectiveWeights
    from tuning.params import Margins
    from tuning.train import CHECKPOINT_VERSION, TuneConfig, _config_record

    out = tmp_path / "tuning"
    args = ["tune", "--iterations", "3", "--batch", "2", "--heldout", "2", "--duration", "1", "--out", str(out)]

    def fails(pattern):
        assert main(args + ["--resume"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and pattern in err, err

    fails("no checkpoint")
    out.mkdir()
    (out / "checkpoint.npz").write_bytes(b"PK\x03\x04 truncated")
    (out / "checkpoint.json").write_text('{"iteration": 2, "hist')
    fails(f"checkpoint file {out / 'checkpoint.json'}: unreadable or not valid JSON")
    cfg = TuneConfig(iterations=3, batch=2, heldout=2, duration=1.0)
    record = _config_record(cfg, ObjectiveWeights(), Margins())
    meta = {"version": CHECKPOINT_VERSION, "iteration": 2, "history": [], **json.loads(json.dumps(record))}
    (out / "checkpoint.json").write_text(json.dumps(meta))
    fails(f"checkpoint file {out / 'checkpoint.npz'}: truncated or corrupt")
    meta["config"]["seed"] = 5
    meta["config"]["learning_rate"] = 0.5
    (out / "checkpoint.json").write_text(json.dumps(meta))
    fails("config.learning_rate: checkpoint 0.5, now 0.05; config.seed: checkpoint 5, now 0")
    meta["config"]["seed"], meta["config"]["learning_rate"], meta["iteration"] = 0, 0.05, 4
    (out / "checkpoint.json").write_text(json.dumps(meta))
    fails("is at iteration 4, past --iterations 3")  # at 3 of 3 a resume reruns the evaluation
    assert main(args) == 2  # without --resume or --force, the folder is not overwritten
    assert "already holds results" in capsys.readouterr().err


def test_compilation_cache_persists_programs_and_can_be_turned_off(tmp_path):
    """configure_compilation_cache (the CLI calls it) points JAX's persistent cache at
    UASNN_COMPILATION_CACHE, so a compiled program is written there and a second process loads it
    instead of compiling (JAX's own cache-hit event); ``off`` leaves it off."""
    script = (
        "import jax, uasnn_jax as u\n"
        "from jax._src import monitoring\n"
        "hits = []\n"
        "monitoring.register_event_listener(lambda event, **kw: hits.append(event) if event.endswith('cache_hits') else None)\n"
        "print(u.configure_compilation_cache())\n"
        "f = jax.jit(lambda x: jax.lax.fori_loop(0, 10, lambda i, y: jax.numpy.sin(y) * x, x))\n"
        "f(1.0).block_until_ready()\n"
        "print(len(hits))\n"
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    env.update(UASNN_COMPILATION_CACHE=str(tmp_path / "cache"), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    run = lambda extra={}: subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120,
                                          env={**env, **extra})
    first = run()
    assert first.returncode == 0, first.stderr
    assert first.stdout.splitlines()[0] == str(tmp_path / "cache")
    assert list((tmp_path / "cache").iterdir()), "nothing was written to the cache"
    assert first.stdout.splitlines()[1] == "0"  # compiled
    second = run()
    assert second.returncode == 0, second.stderr
    assert second.stdout.splitlines()[1] == "1"  # loaded from the cache
    off = run({"UASNN_COMPILATION_CACHE": "off"})
    assert off.returncode == 0, off.stderr
    assert off.stdout.splitlines()[0] == "None"


@pytest.mark.slow  # ≈ 70 s: one device waits 65 s for the other
def test_a_device_may_wait_minutes_for_the_others_at_a_collective():
    """A gradient split over the host devices sums the shared gains' cotangent across them at the
    end, and one device's share can take minutes longer than the other's (sub-stepped scenarios).
    XLA:CPU's defaults abort the process after a 60 s wait there (checked: exit by SIGABRT); with
    configure_cpu's flags the sum waits, without the "may be stuck" log. In a child process (the
    flags are process-wide); a host callback makes device 0 arrive 65 s late."""

    script = (
        "import time, numpy as np, uasnn_jax as u\n"
        "u.configure_cpu(devices=2)\n"
        "import jax, jax.numpy as jnp\n"
        "from jax.sharding import Mesh, PartitionSpec as P\n"
        "def late(x):\n"
        "    time.sleep(65.0 if x[0] == 0 else 0.0)\n"
        "    return x\n"
        "f = lambda x: jax.lax.psum(jax.pure_callback(late, jax.ShapeDtypeStruct(x.shape, x.dtype), x), 'b')\n"
        "mesh = Mesh(np.array(jax.devices()), ('b',))\n"
        "print(float(jax.jit(jax.shard_map(f, mesh=mesh, in_specs=P('b'), out_specs=P()))(jnp.arange(2.0))[0]))\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "1.0"  # 0 + 1
    assert "may be stuck" not in done.stderr


@pytest.mark.slow
def test_a_refused_step_size_exits_cleanly_from_a_fresh_process():
    """A fresh process whose start check refuses the step prints one line and exits with 2 (the
    in-process CLI tests cannot see an abort at the interpreter's exit)."""
    proc = subprocess.run([sys.executable, "-m", "uasnn_jax", "simulate", "--dt", "1.0", "--duration", "10"],
                          capture_output=True, text=True, env={**os.environ, "UASNN_COMPILATION_CACHE": "off"},
                          timeout=600)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert proc.stderr.strip().splitlines() == [proc.stderr.strip()] and "makes RK4 unstable" in proc.stderr
