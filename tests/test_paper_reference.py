"""The speed benchmarks' anchor (bench/paper_reference.py): the paper's loops and the
vectorized rewrite compute the same correlation, and the Bresenham rays are Bresenham's."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import paper_reference as ref  # noqa: E402

from slam_core.io.dataset import open_dataset  # noqa: E402


def test_bresenham_joins_the_ends_in_unit_steps_nearest_the_line() -> None:
    rng = np.random.default_rng(1)
    for x0, y0, x1, y1 in rng.integers(-40, 40, size=(500, 4)):
        cells = ref.bresenham(int(x0), int(y0), int(x1), int(y1))
        assert tuple(cells[:, 0]) == (x0, y0) and tuple(cells[:, -1]) == (x1, y1)
        n = max(abs(x1 - x0), abs(y1 - y0))
        assert cells.shape == (2, n + 1)  # one cell per step of the major axis
        steps = np.abs(np.diff(cells, axis=1))
        assert steps.size == 0 or (steps.max() <= 1 and steps.sum(axis=0).min() >= 1)
        if n:  # every cell within half a cell of the true line on the minor axis
            t = np.arange(n + 1) / n
            assert np.abs(cells[0] - (x0 + t * (x1 - x0))).max() <= 0.5 + 1e-9
            assert np.abs(cells[1] - (y0 + t * (y1 - y0))).max() <= 0.5 + 1e-9
    assert ref.bresenham(3, 4, 3, 4).tolist() == [[3], [4]]
    assert ref.bresenham(0, 0, 5, 2).tolist() == [[0, 1, 2, 3, 4, 5], [0, 0, 1, 1, 2, 2]]


def test_loops_and_vectorized_correlations_agree() -> None:
    rng = np.random.default_rng(2)
    log_odds = rng.normal(0.0, 1.0, size=(120, 120)).astype(np.float32)
    particles = np.column_stack(
        [rng.uniform(-20, 20, 7), rng.uniform(-20, 20, 7), rng.uniform(-3, 3, 7)]
    )
    pts = rng.uniform(-25, 25, size=(60, 2))
    offsets = np.arange(-4, 5) * 1.0

    def cells(xy: np.ndarray) -> np.ndarray:
        return np.clip(((xy + 60.0) / 1.0).astype(np.int64), 0, 119)

    loops = ref.correlate_loops(log_odds, particles, pts, offsets, cells)
    vec = ref.correlate_vectorized(log_odds, particles, pts, offsets, cells)
    assert loops.shape == (7, 81) and np.array_equal(loops, vec)
    assert loops.max() > loops.min()  # the offsets see different parts of the map


def test_each_beam_is_its_own_ray_in_the_paper_map_update() -> None:
    s = ref.PaperSettings()
    log_odds = np.zeros((100, 100), np.float32)
    pts = np.array([[10.2, 0.3], [10.4, 0.1], [0.2, -7.6]])  # two beams end in one cell

    def cells(xy: np.ndarray) -> np.ndarray:
        return np.clip(((xy + 50.0) / 1.0).astype(np.int64), 0, 99)

    ref.map_scan_bresenham(log_odds, np.array([0.5, 0.5, 0.0]), pts, cells, s)
    assert log_odds[60, 50] == pytest.approx(2 * s.log_odds)  # hit by both beams
    assert log_odds[55, 50] == pytest.approx(-2 * s.log_odds)  # crossed by both
    assert log_odds[50, 42] == pytest.approx(s.log_odds) and log_odds[50, 45] < 0


def test_both_styles_run_on_a_drive_and_unknown_styles_are_refused(small_dataset: Path) -> None:
    ds = open_dataset(small_dataset)
    refs = ref.run_anchors(ds, 1.0)
    assert set(refs) == set(ref.STYLES)
    for style, r in refs.items():
        assert r["style"] == style and r["scans"] == 21 and r["particle_scans_per_second"] > 0
    with pytest.raises(ValueError, match="style"):
        ref.run_paper_method(ds, 1.0, replace(ref.PaperSettings(), style="fast"))
