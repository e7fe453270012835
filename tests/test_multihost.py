"""The Monte Carlo over two processes (jax.distributed on localhost, CPU collectives over gloo)
gives the single-process metrics bit for bit; only process 0 writes. docs/montecarlo.md shows
the same two-terminal command."""

import os
import socket
import subprocess
import sys

import numpy as np
import pytest

ARGS = ["--n", "10", "--duration", "1", "--chunk", "4", "--resolve", "2", "--controller", "tsppc"]


def _free_port():
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _montecarlo(out, *extra, env=None):
    return subprocess.Popen([sys.executable, "-m", "uasnn_jax.cli", "montecarlo", *ARGS, "--out", str(out), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)


@pytest.mark.slow  # three processes, each compiling the rollout: ≈ 1 min on 2 cores
def test_two_processes_equal_one_bit_for_bit(tmp_path):
    port = _free_port()
    # process 1 takes its settings from the environment, process 0 from flags: both ways work
    env1 = {**os.environ, "UASNN_COORDINATOR": f"localhost:{port}", "UASNN_NUM_PROCESSES": "2",
            "UASNN_PROCESS_ID": "1"}
    procs = [_montecarlo(tmp_path / "two", "--coordinator", f"localhost:{port}", "--num-processes", "2",
                         "--process-id", "0"),
             _montecarlo(tmp_path / "two", env=env1)]
    single = _montecarlo(tmp_path / "one")
    outputs = [p.communicate(timeout=600)[0] for p in procs + [single]]
    for p, text in zip(procs + [single], outputs):
        assert p.returncode == 0, text
    assert "process 1: done" in outputs[1]
    one, two = np.load(tmp_path / "one" / "metrics.npz"), np.load(tmp_path / "two" / "metrics.npz")
    assert sorted(one.files) == sorted(two.files)
    for name in one.files:
        np.testing.assert_array_equal(one[name], two[name], err_msg=name)
    assert one["tsppc/int_e2"].shape == (10,)
