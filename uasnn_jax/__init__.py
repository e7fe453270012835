"""uasnn_jax: a differentiable JAX simulator of an underwater acoustic sensor network node under the
fault-tolerant prescribed-performance controller (TSPPC) of Qin et al.

The names below are the user's nouns and verbs; everything else is importable from its layer:
``physics`` → ``control`` → ``sim`` → ``analysis`` → ``studies`` → ``output`` → ``cli`` (each imports
only from the ones before it).

Importing the package sets XLA:CPU's flags for this simulator before JAX starts its backend
(``backend.configure_cpu``: every core, loop fusion); ``UASNN_NO_XLA_FLAGS=1`` leaves ``XLA_FLAGS``
alone. Imported after JAX has started, it warns once and changes nothing.
"""

from . import backend

backend.configure_at_import()

from . import analysis, control, physics, sim  # noqa: E402,F401  (the layers, as attributes)
from ._pytree import pytree_dataclass, replace  # noqa: E402
from .analysis import Summary  # noqa: E402
from .backend import configure_cpu  # noqa: E402
from .control import CONTROLLERS, Gains, make_gains, paper_gains, stack_gains  # noqa: E402
from .runtime import configure_compilation_cache  # noqa: E402
from .sim import (Rollout, SamplerSpec, Scenario, build_scenario, paper_scenario, run_rollouts,  # noqa: E402
                  sample_scenarios, simulate, simulate_batch, stack_scenarios)

__version__ = "0.3.0"

__all__ = [
    "Scenario", "paper_scenario", "build_scenario", "stack_scenarios", "SamplerSpec", "sample_scenarios",
    "Gains", "paper_gains", "make_gains", "stack_gains", "CONTROLLERS",
    "simulate", "simulate_batch", "run_rollouts", "Rollout", "Summary",
    "replace", "pytree_dataclass", "configure_cpu", "configure_compilation_cache",
]
