"""The likelihood-field observation model against plain numpy references."""

from __future__ import annotations

import math

import numpy as np
import pytest

from slam_core import kernels, likelihood
from slam_core.grid import TiledGrid


def _trace(grid: TiledGrid, pose: np.ndarray, points: np.ndarray) -> None:
    grid.reserve(-30, -30, 30, 30)
    kernels.update_map(
        pose, points, np.zeros(2), grid.resolution, grid.shift, grid.table, grid.ty0,
        grid.tx0, grid.pool, grid.n_tiles_arr, np.log(4), np.log(4), 100.0,
    )  # fmt: skip


def _walls() -> np.ndarray:
    angles = np.linspace(-np.pi, np.pi, 500, endpoint=False)
    return np.stack([12 * np.cos(angles), 7 * np.sin(angles)], axis=1)


def test_field_window_is_the_gaussian_of_the_distance_to_occupied_cells() -> None:
    grid = TiledGrid(0.2, 8)
    _trace(grid, np.zeros(3), _walls())
    sigma = 0.3
    win = likelihood.field_window(
        (grid.shift, grid.table, grid.ty0, grid.tx0, grid.pool), (-70, -45, 70, 45), 0.2, sigma
    )
    assert win.field.shape == (90, 140) and win.ix0 == -70 and win.iy0 == -45
    rows, cols = np.mgrid[0:90, 0:140]
    cells = np.stack([cols.ravel() - 70, rows.ravel() - 45], axis=1)
    occ = cells[grid.values_at_cells(cells) > 0]
    assert len(occ) > 100
    rng = np.random.default_rng(0)
    for r, c in zip(rng.integers(0, 90, 300), rng.integers(0, 140, 300), strict=True):
        d = np.min(np.hypot(occ[:, 0] - (c - 70), occ[:, 1] - (r - 45))) * 0.2
        want = np.exp(-(d**2) / (2 * sigma**2)) if d < 4 * sigma else 0.0
        assert win.field[r, c] == pytest.approx(want, abs=1e-5)


def test_field_window_distances_are_exact_square_roots() -> None:
    """Bit for bit: the field is computed from the correctly rounded square root of each
    cell's integer squared distance (OpenCV's own square root differed by an ulp from
    process to process, so a back end's result did too) and the C library's exp."""
    grid = TiledGrid(0.2, 8)
    _trace(grid, np.zeros(3), _walls()[::40])  # a few points, so distances reach far
    sigma, res = 2.0, 0.2  # and a wide field
    win = likelihood.field_window(
        (grid.shift, grid.table, grid.ty0, grid.tx0, grid.pool), (-70, -45, 70, 45), res, sigma
    )
    rows, cols = np.mgrid[0:90, 0:140]
    cells = np.stack([cols.ravel() - 70, rows.ravel() - 45], axis=1)
    occ = cells[grid.values_at_cells(cells) > 0]
    d2 = ((cells[:, None, :] - occ[None, :, :]) ** 2).sum(axis=2).min(axis=1)
    dist = np.sqrt(d2.astype(np.float64)).astype(np.float32).reshape(90, 140)
    scale = np.float32(-0.5 * (res / sigma) ** 2)
    near = dist < np.float32(4.0 * sigma / res)
    want = np.zeros_like(dist)
    # the exponential of the float32 argument taken in float64 by slam_core.fpmath, whose
    # bits do not depend on the CPU, then rounded to float32
    want[near] = [math.exp(float(v)) for v in scale * dist[near] * dist[near]]
    assert np.array_equal(win.field, want)


def test_field_window_of_an_empty_map_is_zero() -> None:
    grid = TiledGrid(0.2, 8)
    win = likelihood.field_window(
        (grid.shift, grid.table, grid.ty0, grid.tx0, grid.pool), (0, 0, 10, 5), 0.2, 0.2
    )
    assert win.field.shape == (5, 10) and not win.field.any()


def _bilinear(field: np.ndarray, ix0: int, iy0: int, res: float, xy: np.ndarray) -> np.ndarray:
    u = xy[:, 0] / res - 0.5 - ix0
    v = xy[:, 1] / res - 0.5 - iy0
    cu, cv = np.floor(u).astype(int), np.floor(v).astype(int)
    fx, fy = u - cu, v - cv
    f00, f01 = field[cv, cu], field[cv, cu + 1]
    f10, f11 = field[cv + 1, cu], field[cv + 1, cu + 1]
    return (f00 * (1 - fx) + f01 * fx) * (1 - fy) + (f10 * (1 - fx) + f11 * fx) * fy


def test_correlate_field_matches_numpy_and_refines_below_a_cell() -> None:
    rng = np.random.default_rng(3)
    res, k, n = 0.2, 3, 12
    grid = TiledGrid(res, 8)
    _trace(grid, np.zeros(3), _walls())
    win = likelihood.field_window(
        (grid.shift, grid.table, grid.ty0, grid.tx0, grid.pool), (-90, -60, 90, 60), res, 0.3
    )
    yaws = np.array([0.0, 0.02, -0.02, 0.04, -0.04])
    nb = likelihood.yaw_neighbours(yaws)
    assert nb.tolist() == [[2, 1], [0, 3], [4, 0], [1, -1], [-1, 2]]
    width = 2 * k + 1
    cells = np.arange(-k, k + 1) * res
    dy, dx = np.meshgrid(cells, cells, indexing="ij")
    prior = np.broadcast_to((dx**2 + dy**2) / (2 * 0.5**2), (5, width, width)).copy()
    prior += (yaws**2 / (2 * 0.05**2))[:, None, None]
    # The true pose is (0.13, -0.07, 0.015); particles start around it.
    true = np.array([0.13, -0.07, 0.015])
    c, s = np.cos(true[2]), np.sin(true[2])
    world = _walls()[::4]
    points = (world - true[:2]) @ np.array([[c, -s], [s, c]])
    support = np.ones(len(points), dtype=np.int32)
    support[::7] = 0
    particles = true + np.column_stack(
        [rng.normal(0, 0.2, n), rng.normal(0, 0.2, n), rng.normal(0, 0.01, n)]
    )
    best = np.zeros(n)
    offset = np.zeros((n, 3), dtype=np.int64)
    refined = np.zeros((n, 3))
    scores = np.zeros((n, 5, width, width))
    likelihood.correlate_field(
        particles, points, support, yaws, nb, k, res, win.field, win.ix0, win.iy0, prior,
        np.zeros((0, 5)), scores, best, offset, refined,
    )  # fmt: skip
    keep = support != 0
    for m in range(n):
        ref = np.zeros((5, width, width))
        for j, yaw in enumerate(yaws):
            th = particles[m, 2] + yaw
            rot = np.array([[np.cos(th), np.sin(th)], [-np.sin(th), np.cos(th)]])
            w = particles[m, :2] + points[keep] @ rot
            for a in range(width):
                for b in range(width):
                    shifted = w + [(b - k) * res, (a - k) * res]
                    ref[j, a, b] = _bilinear(win.field, win.ix0, win.iy0, res, shifted).sum()
        ref -= prior
        j, a, b = np.unravel_index(np.argmax(ref), ref.shape)
        assert best[m] == pytest.approx(ref.max(), rel=1e-9)
        assert offset[m].tolist() == [b - k, a - k, j]
        assert np.all(np.abs(refined[m, :2] / res - [b - k, a - k]) <= 0.5)
    # Moving to the refined offset brings the particles close to the true pose.
    moved = particles + refined
    assert np.abs(moved[:, :2] - true[:2]).max() < 0.1
    assert np.abs(moved[:, 2] - true[2]).max() < 0.01
    # Same inputs, same outputs (parallel over particles, one slice each).
    again = np.zeros((n, 3))
    likelihood.correlate_field(
        particles, points, support, yaws, nb, k, res, win.field, win.ix0, win.iy0, prior,
        np.zeros((0, 5)), scores, best.copy(), offset.copy(), again,
    )  # fmt: skip
    assert np.array_equal(again, refined)
    # The serial twin (the back end's single poses) gives the same bits.
    serial = (scores.copy(), best.copy(), offset.copy(), np.zeros((n, 3)))
    likelihood.correlate_field_serial(
        particles, points, support, yaws, nb, k, res, win.field, win.ix0, win.iy0, prior,
        np.zeros((0, 5)), *serial,
    )  # fmt: skip
    assert np.array_equal(serial[1], best) and np.array_equal(serial[2], offset)
    assert np.array_equal(serial[3], refined) and np.array_equal(serial[0], scores)
