"""The control laws the project ships, by the name a gains file and the CLI use."""

from __future__ import annotations

from .gains import Gains
from .pid import PID
from .sliding_mode import SlidingMode

# a gains file's "controller" (docs/controllers.md); "tsppc" is TSPPC/PPC's ``Gains`` (which of the two
# flies is the scenario's: ``CONTROLLERS``)
LAWS = {"tsppc": Gains, "pid": PID, "smc": SlidingMode}


def law_name(controller) -> str:
    """The ``LAWS`` name of a controller's type."""
    for name, cls in LAWS.items():
        if type(controller) is cls:
            return name
    raise ValueError(f"controller: {type(controller).__name__} is not one of the shipped laws {sorted(LAWS)}")
