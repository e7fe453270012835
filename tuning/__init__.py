"""Gradient gain tuning of TSPPC under the Lyapunov conditions (26), on top of uasnn_jax.

The names below load their module on first use (PEP 562): the CLI reads ``tuning.objective``'s
registry for its choices without importing the optimiser and the study writers."""

import importlib

_MODULE_OF = {
    **dict.fromkeys(["ObjectiveWeights", "objective", "scenario_losses"], "objective"),
    **dict.fromkeys(["Margins", "RawParams", "to_gains", "from_gains", "initial_raw"], "params"),
    **dict.fromkeys(["TuneConfig", "train"], "train"),
}
__all__ = list(_MODULE_OF)


def __getattr__(name):
    if name not in _MODULE_OF:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f".{_MODULE_OF[name]}", __name__), name)


def __dir__():
    return sorted(set(globals()) | set(__all__))
