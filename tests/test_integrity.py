"""Results that say what they are, under hostile input: one run per output folder, labels that cannot
collide, strict gains files, no verdict on a fault that never started, guards before compute."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import uasnn_jax as u
from uasnn_jax.cli import gains_flight_label, main
from uasnn_jax.output import flight_array, flight_key
from uasnn_jax.output.records import claim_output, load_gains, release_output, save_gains
from uasnn_jax.studies.montecarlo import Flight, check_flight_labels, check_study_size


def _one_error_line(capsys):
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


@pytest.mark.slow  # two fresh processes compiling a Monte Carlo: the lock itself is tested in-process below
def test_two_runs_into_one_folder_cannot_both_succeed(tmp_path):
    """Two montecarlo runs started together into one --out: one writes, the other exits 2 with one
    line before computing; the folder holds the winner's run and no lock is left behind."""
    out = tmp_path / "X"
    cmd = lambda seed, n: [sys.executable, "-m", "uasnn_jax", "montecarlo", "--n", str(n), "--duration", "2",
                           "--seed", str(seed), "--resolve", "0", "--controller", "tsppc", "--out", str(out)]
    env = os.environ | {"UASNN_COMPILATION_CACHE": "off"}
    procs = [subprocess.Popen(cmd(1, 4), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env),
             subprocess.Popen(cmd(2, 8), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)]
    done = [(p.wait(timeout=600), *p.communicate()) for p in procs]
    codes = sorted(code for code, _, _ in done)
    assert codes == [0, 2], done
    loser = next(err for code, _, err in done if code == 2)
    assert len(loser.strip().splitlines()) == 1 and "is writing this folder" in loser, loser
    winner_n = 4 if done[0][0] == 0 else 8
    assert json.loads((out / "config.json").read_text())["n"] == winner_n
    assert not list(tmp_path.glob(".X.lock"))
    # no fault of these draws starts within the 2 s horizon: none is counted as tolerated
    summary = json.loads((out / "summary.json").read_text())["flights"]["tsppc"]
    faulty = int(np.sum(np.load(out / "metrics.npz")["param_fault_type"] > 0))
    assert summary["faults_never_started"] == faulty > 0
    assert all(summary["within_budget"]["success_by_fault_type"][t]["n"] == 0 for t in u.physics.FAULT_TYPES[1:])
    assert "begin only after the horizon" in (out / "report.md").read_text()


def test_a_claim_of_a_dead_process_is_taken_over(tmp_path):
    out = tmp_path / "Y"
    (tmp_path / ".Y.lock").write_text("999999999 " + os.uname().nodename + "\n")  # no such process
    claim_output(out)
    assert (tmp_path / ".Y.lock").read_text().split()[0] == str(os.getpid())
    release_output(out)
    assert not (tmp_path / ".Y.lock").exists()
    (tmp_path / ".Y.lock").write_text(f"1 {os.uname().nodename}\n")  # a live process (init)
    with pytest.raises(ValueError, match=r"--out .*Y: process 1 on .* is writing this folder"):
        claim_output(out)


def test_flight_labels_cannot_collide():
    g = u.paper_gains()
    with pytest.raises(ValueError, match="two flights are labelled 'tsppc_no_aux'"):
        check_flight_labels([Flight("tsppc_no_aux", "tsppc_no_aux", g), Flight("tsppc_no_aux", "tsppc", g)])
    with pytest.raises(ValueError, match="label 'a/b'"):
        check_flight_labels([Flight("a/b", "tsppc", g)])
    labels = {gains_flight_label("no_aux.json", None), gains_flight_label("fine.json", ([1] * 6, [2] * 6))}
    assert labels == {"tsppc@no_aux", "tsppc@fine+envelope"} and not labels & set(u.CONTROLLERS)
    data = {flight_key("tsppc", "fine_success"): np.ones(2), flight_key("tsppc@fine", "success"): np.zeros(2),
            "ppc_outcome": np.full(2, 3)}  # the earlier layout is still read
    assert flight_array(data, "tsppc", "fine_success").tolist() == [1, 1]
    assert flight_array(data, "ppc", "outcome").tolist() == [3, 3]
    with pytest.raises(KeyError, match="tsppc/outcome"):
        flight_array(data, "tsppc", "outcome")


def _gains_file(tmp_path, **change):
    path = tmp_path / "g.json"
    save_gains(path, u.paper_gains())
    record = json.loads(path.read_text())
    for key, value in change.items():
        target = record
        *parents, leaf = key.split(".")
        for p in parents:
            target = target[p]
        target[leaf] = value
    path.write_text(json.dumps(record))
    return path


@pytest.mark.parametrize("change, message", [
    ({"gains.K1": True}, r"gains.K1 must be a number or a list of 6 numbers, got True"),
    ({"gains.K2": "0.5"}, r"gains.K2 must be a number"),
    ({"gains.K9": [1.0] * 6}, r"unknown gains \['K9'\]"),
    ({"extra": 1}, r"unknown keys \['extra'\]"),
    ({"envelope": "garbage"}, r"envelope must be null or"),
    ({"envelope": {"k": [1.0] * 6, "tf": [-1.0] * 6}}, r"envelope.tf must be > 0"),
    ({"gains.K3": [0.1] * 6}, r"the gains break \(26\): λ_min\(K₃\) − ½ λ_max\(K₄\)² − ½ > 0 fails"),
    ({"gains.P": [5.0] * 6}, r"the gains break \(26\): λ_min\(P K₂\) − ½ λ_max\(P\)² > 0 fails"),
])
def test_gains_files_are_validated_strictly(tmp_path, change, message):
    path = _gains_file(tmp_path, **change)
    with pytest.raises(ValueError, match=message):
        load_gains(path)


def test_unstable_gains_only_when_asked(tmp_path, capsys):
    path = _gains_file(tmp_path, **{"gains.K3": [0.1] * 6})
    assert main(["simulate", "--duration", "1", "--gains", str(path)]) == 2
    assert "--allow-unstable-gains" in _one_error_line(capsys)
    load_gains(path, allow_unstable=True)
    assert main(["simulate", "--duration", "1", "--allow-unstable-gains"]) == 2
    assert "applies to a --gains file" in _one_error_line(capsys)


@pytest.mark.slow  # flies a tuned envelope of its own; the gains file's other fields stay in the default run
def test_a_gains_files_envelope_is_flown_or_refused(tmp_path, capsys):
    path = _gains_file(tmp_path, envelope={"k": [0.2] * 6, "tf": [20.0] * 6})
    assert main(["simulate", "--duration", "2", "--json", "--gains", str(path)]) == 0
    tuned = json.loads(capsys.readouterr().out)
    assert main(["simulate", "--duration", "2", "--json"]) == 0
    preset = json.loads(capsys.readouterr().out)
    assert tuned["max_ratio"] != preset["max_ratio"]  # another envelope flew
    assert main(["reproduce", "--duration", "2", "--gains", str(path), "--out", str(tmp_path / "r")]) == 2
    assert "carries a tuned envelope" in _one_error_line(capsys)


@pytest.mark.parametrize("args, message", [
    (["--seed", "-1"], "argument --seed: must be an integer in [0, 2^63), got -1"),
    (["--seed", "1180591620717411303424"], "argument --seed: must be an integer in [0, 2^63)"),
])
def test_seed_errors_name_the_option(args, message, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["montecarlo", *args])
    assert exit_.value.code == 2 and message in capsys.readouterr().err


def test_guards_before_compute(tmp_path, capsys):
    assert main(["montecarlo", "--num-processes", "2", "--out", str(tmp_path / "m")]) == 2
    assert "--num-processes: runs over several processes only with --coordinator" in _one_error_line(capsys)
    assert main(["montecarlo", "--n", "1000000000", "--out", str(tmp_path / "m")]) == 2
    assert "--n 1000000000: the study would hold about" in _one_error_line(capsys)
    with pytest.raises(ValueError, match="run for about .* days"):
        check_study_size(200_000, u.SamplerSpec(duration=10_000.0), 2)


@pytest.mark.parametrize("fields, message", [
    (dict(fault_types=("abrupt", "abrupt")), "fault_types: must not repeat an entry"),
    (dict(current_period=(1e-9, 30.0)), r"current_period: must be ≥ 10 dt"),
    (dict(current_heading=(0.0, 1e300)), r"current_heading: must lie in \[−2π, 2π\]"),
])
def test_spec_hygiene(fields, message):
    with pytest.raises(ValueError, match=message):
        u.SamplerSpec(**fields)


def test_library_misuse_names_the_argument():
    import jax.numpy as jnp

    sc = u.paper_scenario("straight", "abrupt", duration=1.0, dtype=jnp.float32)
    with pytest.raises(TypeError, match=r"simulate: gains.lam is float64 but the scenario is float32"):
        u.simulate(sc, u.paper_gains())
    plain_lists = u.replace(u.paper_gains(), lam=[0.1] * 6)
    with pytest.raises(TypeError, match=r"gains.lam is a list, not an array"):
        u.simulate(u.paper_scenario("straight", "abrupt", duration=1.0), plain_lists)
    with pytest.raises(ValueError, match="run_rollouts: scenarios must be a batched Scenario"):
        u.run_rollouts(u.paper_scenario("straight", "abrupt", duration=1.0), u.paper_gains())
    batch = u.stack_scenarios([u.paper_scenario("straight", "abrupt", duration=1.0)] * 2)
    with pytest.raises(ValueError, match="devices: an empty list"):
        u.run_rollouts(batch, u.paper_gains(), devices=[])
    with pytest.raises(TypeError, match="Summary.of: expects a Rollout"):
        u.Summary.of({"metrics": 1})
    with pytest.raises(ValueError, match="stack_gains: expects a non-empty list of Gains"):
        u.stack_gains([])


def test_best_of_many_checks_the_folder_it_reads(tmp_path):
    from tuning.best_of_many import read_montecarlo_folder

    src = tmp_path / "mc"
    src.mkdir()
    spec = u.SamplerSpec(duration=40.0)
    (src / "spec.json").write_text(json.dumps(spec.to_dict()))
    (src / "config.json").write_text(json.dumps({"spec": u.SamplerSpec().to_dict(),
                                                 "flights": [{"label": "tsppc", "controller": "tsppc"}]}))
    with pytest.raises(ValueError, match=r"spec.json: differs from the spec recorded in .*config.json"):
        read_montecarlo_folder(src)
    (src / "config.json").write_text(json.dumps({"spec": spec.to_dict(),
                                                 "flights": [{"label": "tsppc", "controller": "tsppc"}]}))
    (src / "metrics.npz").write_bytes(b"")
    with pytest.raises(ValueError, match=r"metrics.npz: not a readable metrics.npz"):
        read_montecarlo_folder(src)
    np.savez(src / "metrics.npz", param_fault_type=np.zeros(3), param_fault_onset=np.zeros(3),
             budget_margin=np.zeros(2), **{"tsppc/outcome": np.zeros(3)})
    with pytest.raises(ValueError, match=r"metrics.npz: arrays of different lengths"):
        read_montecarlo_folder(src)
    np.savez(src / "metrics.npz", param_fault_type=np.zeros(3), budget_margin=np.zeros(3))
    with pytest.raises(ValueError, match=r"metrics.npz: missing array"):
        read_montecarlo_folder(src)


def test_stacked_gains_are_the_rows_whether_concrete_or_traced():
    sets = [u.make_gains(K1=0.2 + 0.1 * k, dtype=jnp.float32) for k in range(5)]
    host = u.stack_gains(sets)
    traced = jax.jit(u.stack_gains)(sets)
    for name in host.parameter_names():
        rows = np.stack([np.asarray(getattr(g, name)) for g in sets])
        for stacked in (host, traced):
            assert getattr(stacked, name).dtype == jnp.float32
            np.testing.assert_array_equal(np.asarray(getattr(stacked, name)), rows)


def test_best_of_many_reads_a_falsification_folder_and_checks_it(tmp_path):
    from tuning.best_of_many import read_falsification_folder

    src = tmp_path / "falsify"
    src.mkdir()
    spec = u.SamplerSpec(duration=40.0)
    draw = lambda k: {"fault_onset": 20.0 + k, "fault_type": 3, "initial_error": [0.1 * k] * 6}
    found = [{"budget_margin": 0.01 * k, "draw": draw(k)} for k in range(3)]
    (src / "counterexamples.json").write_text(json.dumps({"spec": spec.to_dict(), "controller": "tsppc",
                                                          "counterexamples": found}))
    got_spec, draws, records = read_falsification_folder(src)
    assert got_spec == spec and records == found
    np.testing.assert_array_equal(draws["fault_onset"], [20.0, 21.0, 22.0])
    assert draws["initial_error"].shape == (3, 6)
    (src / "counterexamples.json").write_text(json.dumps({"spec": spec.to_dict(), "controller": "pid",
                                                          "counterexamples": found}))
    with pytest.raises(ValueError, match=r"counterexamples.json: counterexamples of 'pid'; best of many varies TSPPC"):
        read_falsification_folder(src)
    (src / "counterexamples.json").write_text(json.dumps({"spec": {"durationn": 1}, "controller": "tsppc"}))
    with pytest.raises(ValueError, match=r"counterexamples.json: not a falsification's counterexamples file"):
        read_falsification_folder(src)


def test_result_folders_honour_the_umask_and_file_errors_name_the_file(tmp_path):
    from uasnn_jax.output.records import result_folder

    old = os.umask(0o022)
    try:
        with result_folder(tmp_path / "r") as tmp:
            (tmp / "a.txt").write_text("x")
    finally:
        os.umask(old)
    assert (tmp_path / "r").stat().st_mode & 0o777 == 0o755
    binary = tmp_path / "b.json"
    binary.write_bytes(b"\xff\xfe\x00\x81")
    with pytest.raises(ValueError, match=r"gains file .*b.json: not a text file"):
        load_gains(binary)
    deep = tmp_path / "d.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ValueError, match=r"gains file .*d.json: nested too deeply"):
        load_gains(deep)
