"""Figures drawn beside the main process (``output.drawing``): the same files, byte for byte, as
drawn in it, and a worker's error reaches the caller."""

import numpy as np
import pytest

from uasnn_jax.output.drawing import Drawing


def _figures(drawing, folder):
    t = np.linspace(0.0, 10.0, 201)
    for i in range(3):
        drawing.draw("fault_profiles", folder / f"profiles_{i}.png", t, {f"k = {i}": np.clip(np.sin(t + i), 0, 1)})


def test_a_worker_draws_the_same_bytes_as_this_process(tmp_path):
    here, there = tmp_path / "here", tmp_path / "there"
    here.mkdir(), there.mkdir()
    with Drawing(workers=0) as drawing:
        _figures(drawing, here)
    with Drawing(workers=1) as drawing:
        _figures(drawing, there)  # the worker draws the first, this process the second, then whichever is free
    names = sorted(p.name for p in here.iterdir())
    assert names == sorted(p.name for p in there.iterdir()) == [f"profiles_{i}.png" for i in range(3)]
    for name in names:
        assert (here / name).read_bytes() == (there / name).read_bytes(), name


def test_a_workers_error_is_raised_and_bad_input_is_refused(tmp_path):
    t = np.arange(3.0)
    with pytest.raises(ValueError, match="must not be None"):
        with Drawing(workers=1) as drawing:
            drawing.draw("fault_profiles", tmp_path / "a.png", t, {"k": None})  # the first figure: the worker's
    assert not (tmp_path / "a.png").exists()
    with pytest.raises(ValueError, match="must not be None"):
        with Drawing(workers=1) as drawing:
            drawing.draw("fault_profiles", tmp_path / "b.png", t, {"k": t})
            drawing.draw("fault_profiles", tmp_path / "c.png", t, {"k": None})  # the second: drawn here
    with pytest.raises(ValueError, match="plots has no figure 'nothing'"):
        Drawing(workers=0).draw("nothing")
    with pytest.raises(ValueError, match="workers: must be an integer ≥ 0"):
        Drawing(workers=-1)


def test_figures_of_a_lost_worker_are_drawn_here(tmp_path):
    """A worker that dies (or never starts) costs a warning, not the figures: its figure and the rest are
    drawn in this process, the same bytes as ever."""
    here = tmp_path / "here"
    here.mkdir()
    with Drawing(workers=0) as drawing:
        _figures(drawing, here)
    with pytest.warns(RuntimeWarning, match="the figure workers stopped"):
        with Drawing(workers=1) as drawing:
            for started in drawing._starting:
                started.result()
            for process in drawing._pool._processes.values():
                process.kill()
                process.join()
            _figures(drawing, tmp_path)
    for name in (p.name for p in here.iterdir()):
        assert (tmp_path / name).read_bytes() == (here / name).read_bytes(), name
