"""The benchmark scripts' own arithmetic (benchmarks/ is not a package: its scripts are loaded by path)."""

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# a while loop of 10 trips whose body runs two fusions and a copy and whose condition runs one, inside a
# conditional whose cheaper branch runs one fusion, after one fusion: counted by hand below
HLO = """HloModule m

%body (p: (s32[], f64[4])) -> (s32[], f64[4]) {
  %p = (s32[], f64[4]) parameter(0)
  %g = f64[4] get-tuple-element(%p), index=1
  %f = f64[4] fusion(%g), kind=kLoop, calls=%fc
  %h = f64[4] fusion(%f), kind=kLoop, calls=%fc
  %c = f64[4] copy(%h)
  ROOT %t = (s32[], f64[4]) tuple(%p, %c)
}

%cond (p: (s32[], f64[4])) -> pred[] {
  %p = (s32[], f64[4]) parameter(0)
  ROOT %lt = pred[] fusion(%p), kind=kLoop, calls=%fc2
}

%cheap (a: f64[4]) -> f64[4] {
  %a = f64[4] parameter(0)
  ROOT %n = f64[4] fusion(%a), kind=kLoop, calls=%fc
}

%dear (a: f64[4]) -> f64[4] {
  %a = f64[4] parameter(0)
  %x = f64[4] fusion(%a), kind=kLoop, calls=%fc
  ROOT %y = f64[4] fusion(%x), kind=kLoop, calls=%fc
}

ENTRY %main (a: f64[4], b: pred[]) -> f64[4] {
  %a = f64[4] parameter(0)
  %b = pred[] parameter(1)
  %e = f64[4] fusion(%a), kind=kLoop, calls=%fc
  %w = (s32[], f64[4]) while(%e), condition=%cond, body=%body, backend_config={"known_trip_count":{"n":"10"}}
  %o = f64[4] get-tuple-element(%w), index=1
  ROOT %r = f64[4] conditional(%b, %o, %o), true_computation=%dear, false_computation=%cheap
}
"""


def test_loop_nests_counted_with_trip_counts_and_the_cheaper_branch():
    """1 (before the loop) + 10 × (3 in the body + 1 in the condition) + 1 (the condition's last test)
    + 1 (the conditional) + 1 (its cheaper branch) = 44 nests; 10 of them copies; 7 fusions written (2 + 1 + 1 + 2 + 1)."""
    anatomy = _load("step_anatomy")
    assert anatomy.kernels_executed(HLO) == (44, 7)
    assert anatomy.kernels_executed(HLO, only="copy") == (10, 7)


def test_a_loop_without_a_known_trip_count_is_refused():
    anatomy = _load("step_anatomy")
    with pytest.raises(ValueError, match="trip count"):
        anatomy.kernels_executed(HLO.replace(', backend_config={"known_trip_count":{"n":"10"}}', ""))
