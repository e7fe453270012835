"""The public surface: explicit rollout options (an option that does nothing in a combination is
refused), the XLA flags set by ``import uasnn_jax``, and the provenance recorded with results."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import uasnn_jax as u
from helpers import GAINS, short_scenario


@pytest.mark.parametrize("kwargs, message", [
    (dict(adjoint="magic"), r"adjoint: must be one of 'autodiff', 'discrete', got 'magic'"),
    (dict(adjoint="discrete"), r"adjoint: 'discrete' .* metrics_only=True"),
    (dict(metrics_only=True, checkpoint_every=10), r"checkpoint_every: .* nothing with adjoint='autodiff'"),
    (dict(metrics_only=True, save_every=10), r"save_every: 10 records nothing with metrics_only=True"),
    (dict(metrics_only=True, adjoint="discrete", checkpoint_every=7), r"checkpoint_every: must be a positive integer dividing"),
    (dict(save_every=True), r"save_every: must be a positive integer"),
])
def test_options_that_do_nothing_or_cannot_work_are_refused(kwargs, message):
    sc = short_scenario(duration=1.0)
    with pytest.raises(ValueError, match=message):
        u.simulate(sc, GAINS, **kwargs)
    with pytest.raises(ValueError, match=message):
        u.simulate_batch(u.stack_scenarios([sc, sc]), GAINS, **kwargs)


def _python(code, **env):
    full = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"} | env
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=full, timeout=120)
    assert out.returncode == 0, out.stderr
    return out


def test_import_sets_the_cpu_flags_before_jax_starts():
    """A plain ``import uasnn_jax`` gives one host device per core (the configured path); the opt-out
    leaves XLA alone; imported after JAX started, it warns once, naming the fix."""
    count = "import uasnn_jax, jax; print(len(jax.devices()))"
    assert int(_python(count).stdout) == (os.cpu_count() or 1)
    assert int(_python(count, UASNN_NO_XLA_FLAGS="1").stdout) == 1
    late = _python("import jax, jax.numpy as jnp; jnp.zeros(1); import uasnn_jax; print(len(jax.devices()))")
    assert int(late.stdout) == 1
    assert late.stderr.count("before uasnn_jax could set its XLA:CPU flags") == 1
    assert "import uasnn_jax" in late.stderr


def test_provenance_ignores_results_and_counts_untracked_files(tmp_path):
    from uasnn_jax.output.records import git_revision, with_provenance

    git = lambda *a: subprocess.run(["git", "-C", str(tmp_path), *a], check=True, capture_output=True, text=True)
    git("init", "-q")
    git("config", "user.email", "t@example.org")
    git("config", "user.name", "t")
    (tmp_path / "src.py").write_text("x = 1\n")
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "old.json").write_text("{}\n")
    git("add", ".")
    git("commit", "-qm", "init")
    head = git("rev-parse", "HEAD").stdout.strip()
    assert git_revision(tmp_path) == head
    (tmp_path / "results" / "old.json").write_text('{"new": 1}\n')  # a run writing results/
    (tmp_path / "results" / "run.json").write_text("{}\n")
    assert git_revision(tmp_path) == head
    (tmp_path / "helper.py").write_text("y = 2\n")  # an untracked source file
    assert git_revision(tmp_path) == head + "+dirty"
    (tmp_path / "helper.py").unlink()
    (tmp_path / "src.py").write_text("x = 2\n")  # a changed tracked file
    dirty = git_revision(tmp_path)
    assert dirty == head + "+dirty"
    report = with_provenance("# Title\nbody\n", {"git_revision": dirty})
    assert report.splitlines()[:3] == ["# Title", "", f"Source: revision `{head[:12]}` **with uncommitted changes** "
                                       "(the revision alone does not reproduce it)."]


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_paper_scenario_is_its_parts_assembled_eagerly(dtype):
    """``paper_scenario`` assembles its Scenario in one compiled program; every leaf equals, bit for bit,
    ``build_scenario`` run operation by operation on the same parts (B₀ included: compiled, r × d would
    be fused into multiply-adds)."""
    from uasnn_jax.control.envelope import paper_envelope
    from uasnn_jax.control.trajectory import paper_trajectory
    from uasnn_jax.physics.current import paper_current
    from uasnn_jax.physics.thrusters import paper_fault
    from uasnn_jax.sim.scenario import build_scenario

    cases = [(("straight", "incipient", "table3", "tsppc"), {}),
             (("spiral", "intermittent", "tf20", "ppc"), dict(u_max=85.0, faulty_thruster=5, current_amplitude=0.4)),
             (("spiral", "abrupt", "table3", "tsppc_variant"),
              dict(initial_error=(0.3, -0.2, 0.1, 0.1, 0.1, 0.1), dt=0.005, model_error=-0.1, duration=20.0))]
    for (trajectory, fault, envelope, controller), kw in cases:
        got = u.paper_scenario(trajectory, fault, envelope=envelope, controller=controller, dtype=dtype, **kw)
        p = dict(u_max=60.0, current_amplitude=0.25, dt=0.01, model_error=0.2, faulty_thruster=0,
                 initial_error=(-1.5, -1.5, -1.5, 1.5, 1.5, 1.5), duration=100.0) | kw
        want = build_scenario(trajectory=paper_trajectory(trajectory, dtype), envelope=paper_envelope(envelope, dtype=dtype),
                              current=paper_current(p["current_amplitude"], dtype),
                              fault=paper_fault(fault, p["faulty_thruster"], dtype), initial_error=p["initial_error"],
                              n_steps=int(round(p["duration"] / p["dt"])), controller=controller,
                              model_error=p["model_error"], u_max=p["u_max"], dt=p["dt"], dtype=dtype)
        assert jax.tree_util.tree_structure(got) == jax.tree_util.tree_structure(want)
        for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(want)[0], jax.tree_util.tree_leaves(got)):
            assert a.dtype == b.dtype and np.array_equal(np.asarray(a), np.asarray(b)), jax.tree_util.keystr(path)
