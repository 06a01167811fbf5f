"""The branch-and-bound matcher (slam_core.search) gives kernels.correlate's answer exactly."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from test_engine import FAST, make_inputs

from slam_core import kernels, search
from slam_core.config import RunParams
from slam_core.engine import SlamEngine
from slam_core.grid import TiledGrid
from slam_core.observation import offset_tables


def _walls_map(rng: np.random.Generator) -> tuple[TiledGrid, np.ndarray]:
    """A map of an ellipse of walls with gaps, traced from a few poses; and scan points."""
    # small tiles (patches straddle tile borders), as wide as the widest window: the
    # exhaustive kernel assumes a window spans at most 2 x 2 tiles
    grid = TiledGrid(0.2, 16)
    angles = np.linspace(-np.pi, np.pi, 500, endpoint=False)
    walls = np.stack([14 * np.cos(angles), 8 * np.sin(angles)], axis=1)
    walls = walls[(angles % 0.7) > 0.1]  # gaps: cells of every kind around the points
    for pose in ([0.0, 0.0, 0.0], [1.5, -0.5, 0.2], [-2.0, 1.0, -0.3]):
        pose_a = np.asarray(pose)
        c, s = np.cos(pose_a[2]), np.sin(pose_a[2])
        local = (walls - pose_a[:2]) @ np.array([[c, -s], [s, c]])
        reach = float(np.abs(walls).max()) + 4.0
        grid.reserve(-reach, -reach, reach, reach)
        kernels.update_map(
            pose_a, np.ascontiguousarray(local), np.zeros(2), grid.resolution, grid.shift,
            grid.table, grid.ty0, grid.tx0, grid.pool, grid.n_tiles_arr, 1.386, 0.4, 100.0,
        )  # fmt: skip
    points = walls[::2] + rng.normal(0, 0.08, walls[::2].shape)
    points[:12] *= 2.5  # beyond the map: unknown cells
    return grid, np.ascontiguousarray(points)


def _both(
    grid: TiledGrid,
    particles: np.ndarray,
    points: np.ndarray,
    params: RunParams,
    support: np.ndarray,
    penalty: np.ndarray,
) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray], int]:
    yaws, prior = offset_tables(params)
    k = params.offsets_k
    out = []
    lookups = 0
    for match in (kernels.correlate, search.correlate):
        n = particles.shape[0]
        best, offset = np.full(n, np.nan), np.full((n, 3), -99, dtype=np.int64)
        got = match(
            particles, points, yaws, k, grid.resolution, grid.shift, grid.table, grid.ty0,
            grid.tx0, grid.pool, prior, support, best, offset,
            kernels.correlation_scratch(n, k), penalty,
        )  # fmt: skip
        lookups = got if got is not None else lookups
        out.append((best, offset))
    return out[0], out[1], lookups


CASES: list[dict[str, Any]] = [
    {},  # the defaults: k = 4, yaw +-0.1 deg, priors 0.05 m and 0.1 deg
    {"offset_sigma": None, "yaw_sigma_deg": None},  # no prior: many ties
    {"offset_sigma": 0.5, "yaw_offsets": 3, "yaw_step_deg": 0.5},
    {"offsets_k": 5, "offset_sigma": 0.3, "yaw_sigma_deg": None},
    {"offsets_k": 2, "yaw_offsets": 0},
    {"offsets_k": 1, "offset_sigma": None, "yaw_offsets": 2},
    {"offsets_k": 0, "yaw_offsets": 1},
    {"offsets_k": 7, "offset_sigma": 1.0, "yaw_sigma_deg": 1.0, "yaw_offsets": 2},
]


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("model", ["known", "occupied"])
@pytest.mark.parametrize("heading", [False, True])
def test_same_best_score_and_offset_as_exhaustive(
    case: dict[str, Any], model: str, heading: bool
) -> None:
    rng = np.random.default_rng(len(str(case)) + 7 * heading)
    grid, points = _walls_map(rng)
    params = RunParams(**case)
    n = 60
    particles = np.column_stack(
        [rng.normal(0, 0.4, n), rng.normal(0, 0.4, n), rng.normal(0, 0.01, n)]
    )
    support = np.ones(len(points), dtype=np.int32)
    if model == "known":
        kernels.support_mask(
            np.array([0.1, -0.1, 0.005]), points, grid.resolution, grid.shift, grid.table,
            grid.ty0, grid.tx0, grid.pool, support,
        )  # fmt: skip
        assert 0 < support.sum() < len(points)
    n_yaw = 2 * params.yaw_offsets + 1
    # A per-particle heading penalty as the engine's gyro prior makes (in points).
    penalty = rng.uniform(0, 3, (n, n_yaw)) if heading else np.zeros((0, n_yaw))
    (best_a, off_a), (best_b, off_b), lookups = _both(
        grid, particles, points, params, support, penalty
    )
    assert np.array_equal(best_a, best_b)
    assert np.array_equal(off_a, off_b)
    width = 2 * params.offsets_k + 1
    exhaustive = int(support.sum()) * n * (width * width + 9 * (n_yaw - 1))
    if not case:  # the defaults' strong prior prunes most offsets
        assert 0 < lookups < 0.7 * exhaustive


def test_ties_go_to_the_first_offset_in_scan_order() -> None:
    """An empty map: every offset scores 0, so the first one without penalty wins."""
    grid = TiledGrid(0.2, 8)
    grid.reserve(-5, -5, 5, 5)
    points = np.random.default_rng(1).uniform(-3, 3, (40, 2))
    particles = np.zeros((5, 3))
    support = np.ones(40, dtype=np.int32)
    for case in ({"offset_sigma": None, "yaw_sigma_deg": None}, {}):
        params = RunParams(**case)
        (best_a, off_a), (best_b, off_b), _ = _both(
            grid, particles, points, params, support, np.zeros((0, 3))
        )
        assert np.array_equal(off_a, off_b) and np.array_equal(best_a, best_b)
    assert off_a[0].tolist() == [0, 0, 0]


def test_scattered_particles_fall_back_to_the_exhaustive_kernel() -> None:
    """Particles metres apart would need huge patches: the answer is still the same."""
    rng = np.random.default_rng(3)
    grid, points = _walls_map(rng)
    particles = np.column_stack([rng.uniform(-8, 8, 30), rng.uniform(-4, 4, 30), np.zeros(30)])
    support = np.ones(len(points), dtype=np.int32)
    (best_a, off_a), (best_b, off_b), _ = _both(
        grid, particles, points, RunParams(), support, np.zeros((0, 3))
    )
    assert np.array_equal(best_a, best_b) and np.array_equal(off_a, off_b)


@pytest.mark.parametrize("extra", [{}, {"heading_sigma_deg": 0.2}, {"correlation": "occupied"}])
def test_engine_runs_are_byte_identical(extra: dict[str, Any]) -> None:
    inputs, _ = make_inputs(laps=0.6)
    runs = []
    for how in ("exhaustive", "multires"):
        engine = SlamEngine(inputs, RunParams(**{**FAST, **extra, "search": how}))
        engine.run()
        traj, grid, stats = engine.result()
        runs.append((traj.poses.tobytes(), grid.to_dense().log_odds.tobytes(), stats["updates"]))
    assert runs[0] == runs[1]
    assert runs[0][2] > 50
