"""Batches of paper cases: describe cases as ``paper_scenario`` keywords, run them in one vmap."""

from __future__ import annotations

import jax

from .rollout import simulate_batch
from .scenario import paper_scenario, stack_scenarios
from .summary import summarize

CONTROLLERS = {  # name → paper_scenario keywords
    "tsppc": dict(controller="tsppc", aux="faithful"),
    "tsppc_no_aux": dict(controller="tsppc", aux="off"),
    "tsppc_variant": dict(controller="tsppc", aux="variant"),
    "ppc": dict(controller="ppc"),
}


def case(name, controller="tsppc", **kwargs):
    """A case: a name, its group keywords and the ``paper_scenario`` keywords."""
    return {"name": name, "controller": controller, "kwargs": {**CONTROLLERS[controller], **kwargs}}


def scenarios_of(cases, **common):
    return stack_scenarios([paper_scenario(**{**common, **c["kwargs"]}) for c in cases])


def run_cases(cases, gains, *, common=None, **simulate_kwargs):
    """One compiled vmap over every case; returns (batched rollout, list of summaries)."""
    batch = scenarios_of(cases, **(common or {}))
    rollout = jax.block_until_ready(simulate_batch(batch, gains, **simulate_kwargs))
    return batch, rollout, summarize(rollout)
