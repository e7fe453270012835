"""Output: figures, records (atomic result folders, gains and spec files) and study writers.

The names below load their module on first use (PEP 562), so that reading a gains file or writing a
record does not import matplotlib, which only the figures need. No public name is also a submodule's
(importing a submodule binds its name in the package, which would shadow such a name)."""

import importlib

_MODULE_OF = {
    **dict.fromkeys(["fault_penalty_rows", "flight_array", "flight_arrays", "flight_key"], "montecarlo"),
    **dict.fromkeys(["jsonable", "load_gains", "load_scenario_file", "load_spec", "prepare_output", "pytree_to_dict",
                     "result_folder", "run_metadata", "save_gains", "with_provenance", "write_json",
                     "write_npz_atomic", "write_text_atomic"], "records"),
}
__all__ = list(_MODULE_OF)


def __getattr__(name):
    if name not in _MODULE_OF:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f".{_MODULE_OF[name]}", __name__), name)


def __dir__():
    return sorted(set(globals()) | set(__all__))
