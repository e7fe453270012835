"""Figures drawn beside the main process: ``Drawing``, a pool of worker processes for ``plots``.

A study's figures are matplotlib's work, single-threaded Python (text layout, ticks, Agg rendering)
of about half a second each; a report of a few dozen figures waits for them after its rollouts have
run. ``Drawing(workers)`` starts its workers when entered, so that their imports happen while the
study still computes, and then shares the figures between them and the main process, one in
``workers + 1`` drawn here: the files are the same whichever process draws them.

The workers are started with ``spawn`` (a fresh interpreter): forking a process that runs JAX's
threads can deadlock the child. They import ``plots`` and never start a JAX backend.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing

from . import plots


def _started():
    """Nothing: a worker that runs it has imported this module, and with it ``plots`` and matplotlib."""


def _draw(name, args, kwargs):
    getattr(plots, name)(*args, **kwargs)


class Drawing:
    """``with Drawing(workers) as drawing: drawing.draw("tracking_errors", path, …)``: each call runs
    ``plots.<name>(…)`` here or in a worker; ``wait()`` (and leaving the block) returns once every
    figure is written and raises the first error of any. ``workers=0`` draws everything here."""

    def __init__(self, workers: int = 1):
        if not (isinstance(workers, int) and not isinstance(workers, bool) and workers >= 0):
            raise ValueError(f"workers: must be an integer ≥ 0, got {workers!r}")
        self.workers = workers
        self._pool = None
        self._pending = []
        self._calls = 0

    def __enter__(self) -> Drawing:
        if self.workers:
            self._pool = concurrent.futures.ProcessPoolExecutor(
                max_workers=self.workers, mp_context=multiprocessing.get_context("spawn"))
            # start every worker now, so that its imports overlap the caller's computing
            self._pending += [self._pool.submit(_started) for _ in range(self.workers)]
        return self

    def draw(self, name: str, *args, **kwargs):
        if not callable(getattr(plots, name, None)):
            raise ValueError(f"draw: plots has no figure {name!r}")
        here = self._pool is None or self._calls % (self.workers + 1) == self.workers
        self._calls += 1
        if here:
            _draw(name, args, kwargs)
        else:
            self._pending.append(self._pool.submit(_draw, name, args, kwargs))

    def wait(self):
        pending, self._pending = self._pending, []
        for future in pending:
            future.result()

    def __exit__(self, kind, error, traceback):
        try:
            if kind is None:
                self.wait()
        finally:
            if self._pool is not None:
                self._pool.shutdown(wait=kind is None, cancel_futures=kind is not None)
                self._pool = None
        return False
