"""The program store (``uasnn_jax.program_store``): a fresh process loads the traced program instead of
tracing it, the loaded program's results equal the plain jit's bit for bit, and the store never
serves a program to inputs, options or a source tree it was not traced for."""

import hashlib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import GAINS, short_scenario
from uasnn_jax import program_store
from uasnn_jax.program_store import StoredJit
from uasnn_jax.sim import rollout as rollout_module
from uasnn_jax.sim.scan import RolloutOptions


@pytest.fixture
def store(tmp_path):
    before = program_store.folder()
    program_store.use_folder(tmp_path / "programs")
    yield tmp_path / "programs"
    program_store.use_folder(before)


def _entries(folder):
    return sorted(folder.glob("*.program")) if folder.exists() else []


def _counting(fn):
    """``fn`` with a count of how often it is traced (a Python call happens only when tracing)."""
    def traced(*args, **kw):
        traced.count += 1
        return fn(*args, **kw)
    traced.count = 0
    traced.__qualname__ = f"counting_{fn.__name__}"
    return traced


def _leaves_equal(a, b):
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    assert ta == tb
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_a_fresh_process_loads_the_rollout_and_gets_the_same_bits(store):
    """Two StoredJit objects over one function stand for two processes: the first traces and stores,
    the second loads the entry without tracing; both equal the plain jit's result bit for bit."""
    sc = short_scenario("spiral", "incipient")
    cfg = rollout_module.metrics_config(sc)
    options = RolloutOptions(metrics_only=True)
    # building the scenario may store programs of its own, once per process: only the rollout's entry counts
    built = set(_entries(store))
    fn = _counting(rollout_module._rollout_one)
    first = StoredJit(fn, static_argnames=("options",))(sc, GAINS, cfg, options=options)
    assert fn.count == 1 and len(set(_entries(store)) - built) == 1
    second = StoredJit(fn, static_argnames=("options",))(sc, GAINS, cfg, options=options)
    assert fn.count == 1, "the second process traced the rollout again"
    plain = jax.jit(rollout_module._rollout_one, static_argnames=("options",))(sc, GAINS, cfg, options=options)
    _leaves_equal(first, plain)
    _leaves_equal(second, plain)
    assert type(second) is type(plain)


def _toy(x, scale, *, power):
    return {"y": jnp.sum(x**power) * scale, "x": x}


def test_every_input_the_program_depends_on_is_in_its_key(store, monkeypatch):
    fn = _counting(_toy)
    call = lambda *a, **k: StoredJit(fn, static_argnames=("power",))(*a, **k)
    x = np.arange(4.0)
    assert float(call(x, 2.0, power=2)["y"]) == 2.0 * 14.0
    assert float(call(x, 3.0, power=2)["y"]) == 3.0 * 14.0 and fn.count == 1  # a new value, the same program
    assert float(call(x, 2.0, power=3)["y"]) == 2.0 * 36.0  # a static argument
    assert float(call(np.arange(5.0), 2.0, power=2)["y"]) == 2.0 * 30.0  # a shape
    assert float(call(x.astype(np.float32), 2.0, power=2)["y"]) == 28.0  # a dtype
    assert float(call(x, np.float64(2.0), power=2)["y"]) == 28.0  # a strong type where a weak one was
    assert fn.count == 5 and len(_entries(store)) == 5
    monkeypatch.setattr(program_store, "_source_digest", "an edited source tree")
    assert float(call(x, 2.0, power=2)["y"]) == 28.0
    assert fn.count == 6 and len(_entries(store)) == 6


def test_the_source_of_a_function_outside_the_package_is_in_its_key(store):
    """A function of this package is covered by the package's digest, one defined elsewhere by its own
    file's; one without a file (a notebook cell's, say) is never stored."""
    assert StoredJit(rollout_module._rollout_one)._own_source == ""
    assert StoredJit(_toy)._own_source == hashlib.sha256(Path(__file__).read_bytes()).hexdigest()
    namespace = {}
    exec("def cell(x):\n    return x * 2\n", {"__name__": "cell"}, namespace)
    cell = StoredJit(namespace["cell"])
    assert cell._own_source is None
    assert float(cell(np.float64(3.0))) == 6.0 and _entries(store) == []


def test_a_damaged_entry_is_traced_again_and_replaced(store):
    fn = _counting(_toy)
    x = np.arange(3.0)
    StoredJit(fn, static_argnames=("power",))(x, 1.0, power=2)
    (entry,) = _entries(store)
    entry.write_bytes(entry.read_bytes()[:100])  # a process killed while writing leaves no such file,
    out = StoredJit(fn, static_argnames=("power",))(x, 1.0, power=2)  # but a disk can
    assert float(out["y"]) == 5.0 and fn.count == 2
    StoredJit(fn, static_argnames=("power",))(x, 1.0, power=2)
    assert fn.count == 2, "the replaced entry was not loaded"


def test_traced_calls_take_the_plain_jit(store):
    fn = _counting(_toy)
    stored = StoredJit(fn, static_argnames=("power",))
    x = jnp.arange(3.0)
    assert float(jax.grad(lambda s: stored(x, s, power=2)["y"])(1.0)) == 5.0
    assert float(jax.vmap(lambda s: stored(x, s, power=2)["y"])(jnp.ones(2))[1]) == 5.0
    assert _entries(store) == []


needs_two_devices = pytest.mark.skipif(jax.device_count() < 2 or program_store._SET_MESH is None,
                                       reason="a split program needs two devices and jax.set_mesh")


@pytest.mark.slow  # two compilations of a batch rollout; the CLI's Monte Carlo tests run this path too
@needs_two_devices
def test_a_batch_split_over_a_mesh_is_stored_and_keeps_its_sharding(store):
    """The batch rollout split over two devices (shard_map) as a fresh process loads it: the same bits
    and the same output sharding as the plain jit's."""
    from uasnn_jax import stack_scenarios
    from uasnn_jax.sim.batch import batch_mesh, rollout_batch_on
    from uasnn_jax.sim.signals import Sharing

    scenarios = stack_scenarios([short_scenario("straight", f, duration=1.0) for f in ("abrupt", "incipient")])
    cfg = rollout_module.metrics_config(scenarios)
    static = dict(options=RolloutOptions(metrics_only=True), sharing=Sharing.detect(scenarios),
                  mesh=batch_mesh(2, scenarios.n_steps, jax.devices()[:2]))
    assert static["mesh"] is not None
    built = set(_entries(store))  # the scenarios' own programs, as in the test above
    fn = _counting(rollout_batch_on)
    make = lambda: StoredJit(fn, static_argnames=tuple(static), mesh_of=lambda mesh, **_: mesh)
    first = make()(scenarios, GAINS, cfg, **static)
    second = make()(scenarios, GAINS, cfg, **static)
    assert fn.count == 1 and len(set(_entries(store)) - built) == 1
    plain = jax.jit(rollout_batch_on, static_argnames=tuple(static))(scenarios, GAINS, cfg, **static)
    _leaves_equal(first, plain)
    _leaves_equal(second, plain)
    assert second.metrics.max_ratio.sharding == plain.metrics.max_ratio.sharding


def test_no_folder_no_store(tmp_path):
    before = program_store.folder()
    program_store.use_folder(None)
    try:
        assert float(StoredJit(_toy, static_argnames=("power",))(np.arange(3.0), 1.0, power=2)["y"]) == 5.0
    finally:
        program_store.use_folder(before)
    assert not any(tmp_path.iterdir())


def test_static_arguments_are_keywords(store):
    with pytest.raises(TypeError, match="power"):
        StoredJit(_toy, static_argnames=("power",))(np.arange(3.0), 1.0, powr=2)


@pytest.fixture
def compile_events():
    """A list that fills with the names of JAX's compilation events (tracing, lowering, compiling)
    during the test."""
    events = []

    def listen(name, _secs, **_):
        if name.startswith("/jax/core/compile/"):
            events.append(name)

    jax.monitoring.register_event_duration_secs_listener(listen)
    yield events
    jax.monitoring.unregister_event_duration_listener(listen)


def test_a_prepared_program_is_compiled_before_its_call_and_the_call_compiles_nothing(store, compile_events):
    """``prepare`` traces and lowers here and compiles in a background thread; the call then waits for
    it and runs that program: no tracing, lowering or compiling of its own, and the plain jit's bits."""
    fn = _counting(_toy)
    stored = StoredJit(fn, static_argnames=("power",))
    x = np.arange(5.0)
    events = compile_events
    stored.prepare(x, 2.0, power=3)
    (thread,) = stored._pending.values()
    thread.join()
    assert fn.count == 1 and "/jax/core/compile/backend_compile_duration" in events
    seen = len(events)
    out = stored(x, 2.0, power=3)
    assert events[seen:] == [] and fn.count == 1 and stored._pending == {}
    _leaves_equal(out, jax.jit(_toy, static_argnames=("power",))(x, 2.0, power=3))
    stored.prepare(x, 5.0, power=3)  # this program has run here already: nothing to prepare
    assert stored._pending == {}


def test_a_failed_preparation_leaves_the_call_to_raise(store):
    def broken(x):
        raise ValueError("refused while tracing")

    stored = StoredJit(broken)
    stored.prepare(np.arange(3.0))  # traced here: the error is swallowed and nothing is compiled
    assert stored._pending == {}
    with pytest.raises(ValueError, match="refused while tracing"):
        stored(np.arange(3.0))
    assert _entries(store) == []


def test_only_concrete_stored_calls_are_prepared(store):
    stored = StoredJit(_toy, static_argnames=("power",))
    jax.jit(lambda x: stored.prepare(x, 1.0, power=2) or x)(jnp.arange(3.0))  # under a trace
    before = program_store.folder()
    program_store.use_folder(None)
    try:
        stored.prepare(np.arange(3.0), 1.0, power=2)  # no store configured
    finally:
        program_store.use_folder(before)
    assert stored._pending == {}
