"""The CLI: a thin layer; bad values give a message and exit code 2, not a traceback."""

import json
import subprocess
import sys

import pytest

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


def test_simulate_replays_a_scenario_file(tmp_path, capsys):
    """``simulate --scenario`` flies a file's draw (``sim.scenario_of_draw`` of its spec) and gives the
    library's summary of that scenario bit for bit (the command's one rollout compiled quick, as
    ``simulate(..., optimise=False)``); a counterexamples file needs ``--index`` when it
    holds several, and the paper-case options are refused beside a file."""
    import jax
    import jax.numpy as jnp

    import uasnn_jax as u
    from uasnn_jax.output.records import dumps
    from uasnn_jax.sim.sampling import draw_parameters, scenario_of_draw

    spec = u.SamplerSpec(duration=2.0)
    draws = jax.device_get(draw_parameters(jax.random.PRNGKey(5), 2, spec))
    one = lambda i: {k: v[i].tolist() for k, v in draws.items()}
    single = tmp_path / "one.json"
    single.write_text(json.dumps({"spec": spec.to_dict(), "draw": one(1)}))
    assert main(["simulate", "--scenario", str(single), "--json"]) == 0
    replayed = capsys.readouterr().out
    sc = scenario_of_draw({k: jnp.asarray(v[1]) for k, v in draws.items()}, spec)
    expected = u.Summary.of(u.simulate(sc, u.paper_gains(), metrics_only=True, optimise=False)).row(0)
    assert replayed == dumps(expected)
    several = tmp_path / "counterexamples.json"
    several.write_text(json.dumps({"spec": spec.to_dict(), "counterexamples": [{"draw": one(0)}, {"draw": one(1)}]}))
    assert main(["simulate", "--scenario", str(several), "--index", "1", "--json"]) == 0
    assert capsys.readouterr().out == replayed
    assert main(["simulate", "--scenario", str(several)]) == 2
    assert "--index: " in capsys.readouterr().err
    assert main(["simulate", "--scenario", str(single), "--case", "spiral"]) == 2
    assert "drop --case" in capsys.readouterr().err
    broken = tmp_path / "broken.json"
    broken.write_text(json.dumps({"spec": spec.to_dict(), "draw": {**one(0), "fault_onset": "soon"}}))
    assert main(["simulate", "--scenario", str(broken)]) == 2
    assert "draw['fault_onset']" in capsys.readouterr().err


def test_the_search_commands_state_their_defaults_and_refuse_what_does_nothing(capsys):
    """``minimax``'s help states MinimaxConfig's own defaults (the parser leaves them to it); ``falsify``
    refuses a --controller beside a --gains file, and ``frontier`` an empty bracket — before any compute."""
    import argparse

    from tuning.minimax import MinimaxConfig
    from uasnn_jax.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    helps = {a.dest: a.help for a in sub.choices["minimax"]._actions}
    for name in ("rounds", "steps", "sigma", "learning_rate", "margin", "pool", "draws", "starts", "descent", "refine",
                 "iterations"):
        assert f"(default {getattr(MinimaxConfig(), name):g})" in helps[name], name
    assert f"(default {MinimaxConfig().adversary})" in helps["adversary"]
    assert f"(default {MinimaxConfig().tuner})" in helps["tuner"]
    from tuning.minimax import EVAL_BUDGET, OBJECTIVE
    assert f"(default {EVAL_BUDGET}," in helps["eval_budget"]
    assert f"(default {OBJECTIVE}:" in helps["objective"]
    assert main(["minimax", "--draws", "8", "--out", "/nonexistent/never"]) == 2
    assert "--draws: do nothing with --adversary gradient" in capsys.readouterr().err
    assert main(["minimax", "--adversary", "random-floor", "--refine", "8", "--out", "/nonexistent/never"]) == 2
    assert "--refine: do nothing with --adversary random-floor" in capsys.readouterr().err
    assert main(["minimax", "--tuner", "gradient", "--sigma", "0.2", "--out", "/nonexistent/never"]) == 2
    assert "--sigma: does nothing with --tuner gradient" in capsys.readouterr().err
    assert main(["falsify", "--controller", "ppc", "--gains", "results/tuning/tuned_gains.json", "--out",
                 "/nonexistent/never"]) == 2
    assert "a --gains file names its own law" in capsys.readouterr().err
    assert main(["frontier", "--low", "0.1", "--high", "0.0", "--out", "/nonexistent/never"]) == 2
    assert "--low 0.1: must be below --high 0" in capsys.readouterr().err


def test_the_searches_for_counterexamples_offer_no_float32():
    """Near the thrust budget float32 rollouts lose draws that float64 keeps (docs/falsify.md,
    "Precision"): the commands that hunt those draws run in float64 and do not offer --float32; the
    others do."""
    import argparse

    from uasnn_jax.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    offers = {name: any("--float32" in a.option_strings for a in p._actions) for name, p in sub.choices.items()}
    assert offers == {"simulate": True, "reproduce": True, "montecarlo": True, "tune": True, "falsify": False,
                      "frontier": False, "minimax": False, "best-of-many": False}


def test_reproduce_refuses_a_negative_figure_worker_count(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["reproduce", "--figure-workers", "-1"])
    assert stop.value.code == 2
    assert "--figure-workers: must be an integer ≥ 0, got -1" in capsys.readouterr().err
