"""The CLI: a thin layer; bad values give a message and exit code 2, not a traceback."""

import json
import subprocess
import sys

from uasnn_jax.cli import main


def test_simulate_prints_a_summary(capsys):
    assert main(["simulate", "--case", "straight", "--fault", "incipient", "--duration", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["violated"] is False and 0 < out["max_ratio"] < 1
    assert out["valid_duration"] == 2.0


def test_bad_value_exits_cleanly():
    proc = subprocess.run([sys.executable, "-m", "uasnn_jax", "simulate", "--dt", "0"],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert "dt: must be > 0" in proc.stderr and "Traceback" not in proc.stderr
