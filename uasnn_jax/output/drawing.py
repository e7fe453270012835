"""Figures drawn beside the main process: ``Drawing``, a pool of worker processes for ``plots``.

A study's figures are matplotlib's work, single-threaded Python (text layout, ticks, Agg rendering)
of about half a second each; a report of a few dozen figures waits for them after its rollouts have
run. ``Drawing(workers)`` starts its workers when entered, so that their imports happen while the
study still computes, and then shares the figures between them and the main process, each drawn by
whichever is free next: the files are the same whichever process draws them.

The workers are started with ``spawn`` (a fresh interpreter): forking a process that runs JAX's
threads can deadlock the child. They import ``plots`` and never start a JAX backend.
"""

from __future__ import annotations

import collections
import concurrent.futures
import concurrent.futures.process
import multiprocessing
import os
import warnings

from . import plots

MAX_WORKERS = 3  # a report's two dozen figures gain little from more


def default_workers() -> int:
    """One worker per core beyond this process's, at most ``MAX_WORKERS``."""
    return max(0, min(MAX_WORKERS, (os.cpu_count() or 1) - 1))


def _started():
    """Nothing: a worker that runs it has imported this module, and with it ``plots`` and matplotlib."""


def _draw(name, args, kwargs):
    getattr(plots, name)(*args, **kwargs)


class Drawing:
    """``with Drawing(workers) as drawing: drawing.draw("tracking_errors", path, …)``: each call queues
    ``plots.<name>(…)``; ``wait()`` (and leaving the block) draws the queue, each figure in whichever of
    this process and the workers is free next, and returns once every file is written, raising the first
    error of any. ``workers=0`` draws everything here."""

    def __init__(self, workers: int = 1):
        if not (isinstance(workers, int) and not isinstance(workers, bool) and workers >= 0):
            raise ValueError(f"workers: must be an integer ≥ 0, got {workers!r}")
        self.workers = workers
        self._pool = None
        self._starting = []
        self._queue = collections.deque()

    def __enter__(self) -> Drawing:
        if self.workers:
            self._pool = concurrent.futures.ProcessPoolExecutor(
                max_workers=self.workers, mp_context=multiprocessing.get_context("spawn"))
            # start every worker now, so that its imports overlap the caller's computing
            self._starting = [self._pool.submit(_started) for _ in range(self.workers)]
        return self

    def draw(self, name: str, *args, **kwargs):
        if not callable(getattr(plots, name, None)):
            raise ValueError(f"draw: plots has no figure {name!r}")
        self._queue.append((name, args, kwargs))

    def wait(self):
        queue, self._queue = self._queue, collections.deque()
        running = {future: None for future in self._starting}  # future -> its figure (None: a worker's start)
        self._starting = []
        while queue or running:
            try:
                self._top_up(queue, running)
                if queue:
                    _draw(*queue.popleft())  # this process draws the next one meanwhile
                else:
                    concurrent.futures.wait(running, return_when=concurrent.futures.FIRST_COMPLETED)
                for future in [f for f in running if f.done()]:
                    future.result()
                    running.pop(future)
            except concurrent.futures.process.BrokenProcessPool as err:
                queue.extend(job for job in running.values() if job is not None)
                running.clear()
                self._lose_workers(err)

    def _top_up(self, queue, running):
        while self._pool is not None and queue and len(running) < self.workers:
            job = queue.popleft()
            try:
                running[self._pool.submit(_draw, *job)] = job
            except concurrent.futures.process.BrokenProcessPool:
                queue.appendleft(job)
                raise

    def _lose_workers(self, err):
        """A worker died or could not start (e.g. a main module that starts the command again when a
        spawned worker imports it): its figures and every later one are drawn here."""
        warnings.warn(f"uasnn_jax.output.drawing: the figure workers stopped ({err}); drawing the remaining "
                      "figures in this process", RuntimeWarning, stacklevel=3)
        self._pool.shutdown(wait=False, cancel_futures=True)
        self._pool = None

    def __exit__(self, kind, error, traceback):
        try:
            if kind is None:
                self.wait()
        finally:
            if self._pool is not None:
                self._pool.shutdown(wait=kind is None, cancel_futures=kind is not None)
                self._pool = None
        return False
