"""Test-wide settings: float64, the CLI's XLA settings (a batch spreads over both cores), and one
persistent compilation cache and program store for this test session that the subprocesses (CLI and
notebook runs) share, so a rollout traced and compiled once is not compiled again in another process."""

import os
import tempfile

os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", tempfile.mkdtemp(prefix="uasnn-test-jax-cache-"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
os.environ.setdefault("JAX_ENABLE_X64", "1")

import uasnn_jax  # noqa: E402,F401  (sets XLA's flags, as for every user: one host device per core)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
# the program store beside that cache, as in the CLI: the tests' programs and the subprocesses' are then
# the same stored modules, which the compilation cache serves to both
uasnn_jax.configure_compilation_cache()


def pytest_collection_modifyitems(config, items):
    """Notebooks and subprocess runs last: they then find the unit tests' compiled rollouts in the
    persistent cache instead of compiling them first."""
    last = ("test_notebooks.py",)
    items.sort(key=lambda item: item.nodeid.split("::")[0].endswith(last))
