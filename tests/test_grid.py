"""The tiled log-odds grid and the compiled map kernels."""

from __future__ import annotations

import numpy as np
import pytest

from slam_core import kernels
from slam_core.errors import ParameterError
from slam_core.grid import TiledGrid

LOG4 = float(np.log(4.0))


def _trace(
    grid: TiledGrid,
    pose: np.ndarray,
    points: np.ndarray,
    clamp: float = 100.0,
    free_stop: float = 0.0,
) -> int:
    reach = float(np.abs(points).max()) + 2.0
    grid.reserve(pose[0] - reach, pose[1] - reach, pose[0] + reach, pose[1] + reach)
    return kernels.update_map(
        np.asarray(pose, dtype=np.float64),
        np.ascontiguousarray(points, dtype=np.float64),
        np.zeros(2),
        grid.resolution,
        grid.shift,
        grid.table,
        grid.ty0,
        grid.tx0,
        grid.pool,
        grid.n_tiles_arr,
        LOG4,
        LOG4,
        clamp,
        free_stop,
    )


@pytest.mark.parametrize("resolution", [0.1, 0.2, 1.0])
def test_world_to_cell_and_back(resolution: float) -> None:
    rng = np.random.default_rng(0)
    grid = TiledGrid(resolution, 16)
    xy = rng.uniform(-500.0, 500.0, size=(1000, 2))
    cells = grid.world_to_cell(xy)
    centres = grid.cell_to_world(cells)
    # A point lies in its cell: within half a cell of the centre, on both axes.
    assert np.all(np.abs(centres - xy) <= resolution / 2 + 1e-9)
    assert np.array_equal(grid.world_to_cell(centres), cells)
    # Negative coordinates floor, not truncate: -0.01 m is cell -1.
    assert grid.world_to_cell(np.array([-0.01, 0.01])).tolist() == [-1, 0]


def test_bad_grid_parameters() -> None:
    with pytest.raises(ParameterError):
        TiledGrid(0.0)
    with pytest.raises(ParameterError):
        TiledGrid(0.2, 48)


def bresenham(x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
    """(L, 2) cells of the line from (x0, y0) to (x1, y1), both included: the reference the
    map update's inlined ray tracing (kernels.py) is checked against."""
    dx, dy = abs(x1 - x0), -abs(y1 - y0)
    sx, sy = (1 if x0 < x1 else -1), (1 if y0 < y1 else -1)
    err, x, y, cells = dx + dy, x0, y0, [(x0, y0)]
    while (x, y) != (x1, y1):
        e2 = 2 * err
        if e2 >= dy:
            err, x = err + dy, x + sx
        if e2 <= dx:
            err, y = err + dx, y + sy
        cells.append((x, y))
    return np.array(cells, dtype=np.int64)


def test_bresenham_matches_a_dense_line() -> None:
    rng = np.random.default_rng(1)
    for _ in range(200):
        x0, y0, x1, y1 = (int(v) for v in rng.integers(-40, 40, size=4))
        line = bresenham(x0, y0, x1, y1)
        assert line[0].tolist() == [x0, y0] and line[-1].tolist() == [x1, y1]
        steps = np.abs(np.diff(line, axis=0))
        assert np.all(steps.max(axis=1) == 1)  # 8-connected, no repeats, no gaps
        assert len(line) == max(abs(x1 - x0), abs(y1 - y0)) + 1
        # Every cell is within half a cell of the continuous segment (through centres).
        d = np.array([x1 - x0, y1 - y0], dtype=float)
        if np.any(d):
            rel = line - [x0, y0]
            dist = np.abs(rel[:, 0] * d[1] - rel[:, 1] * d[0]) / np.linalg.norm(d)
            assert np.all(dist <= 0.5 * np.abs(d).sum() / np.linalg.norm(d) + 1e-9)


def test_ray_marks_free_cells_and_the_hit() -> None:
    grid = TiledGrid(0.5, 16)
    pose = np.array([0.1, 0.1, 0.0])
    end = np.array([[10.1, 3.1]])
    assert _trace(grid, pose, end) == 0
    line = bresenham(0, 0, 20, 6)
    values = grid.values_at_cells(line)
    assert np.allclose(values[:-1], -LOG4)
    assert np.isclose(values[-1], LOG4)
    # Nothing else was touched.
    dense = grid.to_dense()
    assert np.count_nonzero(dense.log_odds) == len(line)
    assert np.isclose(dense.log_odds.sum(), -LOG4 * (len(line) - 2))


def test_ray_in_any_direction_and_across_negative_tiles() -> None:
    rng = np.random.default_rng(2)
    grid = TiledGrid(0.2, 8)
    pose = np.array([-3.3, 2.7, 0.4])
    angles = rng.uniform(-np.pi, np.pi, 50)
    ranges = rng.uniform(1.0, 9.0, 50)
    pts = np.stack([ranges * np.cos(angles), ranges * np.sin(angles)], axis=1)
    assert _trace(grid, pose, pts) == 0
    c, s = np.cos(pose[2]), np.sin(pose[2])
    world = pose[:2] + pts @ np.array([[c, s], [-s, c]])
    ends = grid.world_to_cell(world)
    origin = grid.world_to_cell(pose[:2])
    for end in ends:
        line = bresenham(int(origin[0]), int(origin[1]), int(end[0]), int(end[1]))
        # The end cell was hit at least once; its value is at least the hit minus any frees
        # of later rays crossing it, so just check cells of the line are known.
        assert np.all(grid.values_at_cells(line) != 0.0)
    assert grid.n_tiles <= (2 * 10 / (0.2 * 8) + 2) ** 2


def test_log_odds_are_clamped() -> None:
    grid = TiledGrid(1.0, 16)
    pose = np.array([0.5, 0.5, 0.0])
    for _ in range(10):
        _trace(grid, pose, np.array([[5.0, 0.0]]), clamp=3.0)
    line = bresenham(0, 0, 5, 0)
    values = grid.values_at_cells(line)
    assert np.allclose(values[:-1], -3.0)
    assert np.isclose(values[-1], 3.0)


def test_grid_grows_with_area_seen_not_a_square() -> None:
    grid = TiledGrid(0.2, 64)
    # A long thin corridor of rays along x: memory follows the corridor, not its square.
    for x in np.arange(0.0, 2000.0, 50.0):
        _trace(grid, np.array([x, 0.0, 0.0]), np.array([[50.0, 1.0], [50.0, -1.0]]))
    tiles_along = 2050.0 / (0.2 * 64)
    # The rays span y in [-1, 1] m: two rows of tiles (y = 0 is a tile border).
    assert tiles_along <= grid.n_tiles <= 2 * (tiles_along + 2)
    assert grid.table.size < 20 * 400  # the tile table is small too
    dense = grid.to_dense()
    assert dense.log_odds.shape[1] >= 2000 / 0.2
    assert dense.log_odds.shape[0] <= 3 * 64


def test_dense_map_indexing_and_state_round_trip() -> None:
    grid = TiledGrid(0.25, 16)
    _trace(grid, np.array([-7.0, 3.0, 0.3]), np.array([[6.0, 1.0], [4.0, -3.0], [-5.0, 2.0]]))
    dense = grid.to_dense()
    rng = np.random.default_rng(3)
    cells = rng.integers(
        low=[dense.ix0, dense.iy0],
        high=np.array([dense.ix0, dense.iy0], dtype=np.int64) + dense.log_odds.shape[::-1],
        size=(300, 2),
    )
    xy = grid.cell_to_world(cells)
    rc = dense.world_to_index(xy)
    assert np.array_equal(dense.log_odds[rc[:, 0], rc[:, 1]], grid.values_at_cells(cells))
    assert np.allclose(dense.origin, [dense.ix0 * 0.25, dense.iy0 * 0.25])

    copy = TiledGrid.from_state_dict(grid.state_dict())
    assert np.array_equal(copy.to_dense().log_odds, dense.log_odds)
    assert np.array_equal(copy.values_at_cells(cells), grid.values_at_cells(cells))


def _reference_best(
    grid: TiledGrid, particle: np.ndarray, points: np.ndarray, k: int, keep: np.ndarray
) -> tuple[int, int, int]:
    """Best occupied count and its [dy + k, dx + k] window index, by plain numpy."""
    c, s = np.cos(particle[2]), np.sin(particle[2])
    world = particle[:2] + points @ np.array([[c, s], [-s, c]])
    cells = grid.world_to_cell(world)
    counts = np.zeros((2 * k + 1, 2 * k + 1), dtype=np.int64)
    for a in range(-k, k + 1):
        for b in range(-k, k + 1):
            counts[a + k, b + k] = (grid.values_at_cells(cells[keep] + [b, a]) > 0).sum()
    row, col = np.unravel_index(np.argmax(counts), counts.shape)
    return int(counts.max()), int(row), int(col)


@pytest.mark.parametrize("support_mode", [False, True])
def test_correlation_kernel_matches_numpy(support_mode: bool) -> None:
    rng = np.random.default_rng(4)
    grid = TiledGrid(0.2, 8)  # small tiles: many windows straddle tile borders
    # A map of a few walls.
    angles = np.linspace(-np.pi, np.pi, 400, endpoint=False)
    walls = np.stack([12 * np.cos(angles), 7 * np.sin(angles)], axis=1)
    _trace(grid, np.zeros(3), walls)
    k = 3
    particles = np.column_stack(
        [rng.normal(0, 0.3, 20), rng.normal(0, 0.3, 20), rng.normal(0, 0.02, 20)]
    )
    points = walls[::3] + rng.normal(0, 0.05, walls[::3].shape)
    points[:10] *= 3.0  # beyond the map: unknown cells
    support = np.ones(len(points), dtype=np.int32)
    if support_mode:
        ref = np.array([0.05, -0.05, 0.01])
        n_known = kernels.support_mask(
            ref, points, grid.resolution, grid.shift, grid.table, grid.ty0, grid.tx0,
            grid.pool, support,
        )  # fmt: skip
        assert n_known == support.sum() and 0 < n_known <= len(points) - 10
        c, s = np.cos(ref[2]), np.sin(ref[2])
        ref_cells = grid.world_to_cell(ref[:2] + points @ np.array([[c, s], [-s, c]]))
        assert np.array_equal(support != 0, grid.values_at_cells(ref_cells) != 0)
    best = np.zeros(20)
    offset = np.zeros((20, 3), dtype=np.int64)
    kernels.correlate(
        particles, points, np.zeros(1), k, grid.resolution, grid.shift, grid.table, grid.ty0,
        grid.tx0, grid.pool, np.zeros((1, 2 * k + 1, 2 * k + 1)), support, best, offset,
        kernels.correlation_scratch(20, k), np.zeros((0, 1)),
    )  # fmt: skip
    for n in range(20):
        top, a, b = _reference_best(grid, particles[n], points, k, support != 0)
        assert best[n] == top
        # Ties go to the first offset in row-major (dy, dx) order, as np.argmax does.
        assert offset[n].tolist() == [b - k, a - k, 0]


def test_correlation_per_particle_yaw_penalty() -> None:
    """A per-particle yaw penalty is subtracted from the score and steers the yaw choice."""
    rng = np.random.default_rng(5)
    grid = TiledGrid(0.2, 8)
    angles = np.linspace(-np.pi, np.pi, 400, endpoint=False)
    walls = np.stack([12 * np.cos(angles), 7 * np.sin(angles)], axis=1)
    _trace(grid, np.zeros(3), walls)
    k, n = 2, 10
    particles = np.column_stack([rng.normal(0, 0.1, n), rng.normal(0, 0.1, n), np.zeros(n)])
    points = walls[::3]
    support = np.ones(len(points), dtype=np.int32)
    yaws = np.array([0.0, 0.01, -0.01])
    prior = np.zeros((3, 2 * k + 1, 2 * k + 1))

    def run(penalty: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        best, offset = np.zeros(n), np.zeros((n, 3), dtype=np.int64)
        kernels.correlate(
            particles, points, yaws, k, grid.resolution, grid.shift, grid.table, grid.ty0,
            grid.tx0, grid.pool, prior, support, best, offset,
            kernels.correlation_scratch(n, k), penalty,
        )  # fmt: skip
        return best, offset

    base_best, base_off = run(np.zeros((0, 3)))
    same_best, same_off = run(np.full((n, 3), 2.5))
    assert np.array_equal(same_best, base_best - 2.5)
    assert np.array_equal(same_off, base_off)
    # Forbid yaw offset 0 and -0.01 for every particle: all pick +0.01.
    pen = np.zeros((n, 3))
    pen[:, [0, 2]] = 1e6
    _, off = run(pen)
    assert np.all(off[:, 2] == 1)


def test_grazing_beams_do_not_erase_the_wall_with_free_stop() -> None:
    # Returns every 0.5 m along a wall at y = 5.1 m, seen from the origin: the far beams
    # run inside the wall's row of cells for metres before they end.
    wall = np.stack([np.arange(5.0, 40.0, 0.5), np.full(70, 5.1)], axis=1)
    pose = np.zeros(3)
    hits = TiledGrid(0.2, 16).world_to_cell(wall)
    plain = TiledGrid(0.2, 16)
    _trace(plain, pose, wall)
    assert (plain.values_at_cells(hits) < 0.5 * LOG4).sum() > 20  # most of the wall erased
    aware = TiledGrid(0.2, 16)
    _trace(aware, pose, wall, free_stop=0.4)
    assert np.all(aware.values_at_cells(hits) > 0.5 * LOG4)
    # Head on, the trace still clears the beam up to free_stop short of its end.
    ahead = TiledGrid(0.2, 16)
    _trace(ahead, pose, np.array([[10.1, 0.1]]), free_stop=0.4)
    values = ahead.values_at_cells(bresenham(0, 0, 50, 0))
    assert np.allclose(values[:-3], -LOG4) and np.all(values[-3:-1] == 0) and values[-1] > 0
