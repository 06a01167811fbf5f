"""Scan-to-submap matching for the pose-graph back end, on the engine's own kernels.

A submap is a fresh tiled occupancy grid with a few keyframes' scans ray traced at their
current poses (``kernels.update_map``, as the engine maps); a query is matched on its
likelihood field (``likelihood.field_window`` and ``likelihood.correlate_field_serial``, the
engine's field observation model with one "particle" and no prior): a coarse search over
a wide window, then a fine one around its best. The coarse score volume also gives the
second-best peak outside an exclusion zone (the ambiguity of the match); the moments of a
score volume give a match's covariance (Olson 2009).

Poses (3,) [x, y, yaw] world, m and rad; points (P, 2) in the vehicle frame, m.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numba import njit

from slam_core import fpmath, kernels, likelihood, match_pruned
from slam_core.grid import TiledGrid
from slam_core.se2 import compose


@dataclass(frozen=True)
class MapModel:
    """Log-odds of the submaps and incidence-aware misses (as the run's map:
    ``RunParams.log_odds_*``, ``RunParams.free_stop`` m, 0: off)."""

    log_odds_hit: float = math.log(4.0)
    log_odds_free: float = math.log(4.0)
    log_odds_clamp: float = 100.0
    free_stop: float = 0.0


@dataclass(frozen=True)
class Search:
    """One correlative search: +-``xy`` m (whole cells of ``resolution``), +-``yaw_deg``
    in steps of ``yaw_step_deg``, on a field of width ``sigma`` m."""

    resolution: float
    sigma: float
    xy: float
    yaw_deg: float
    yaw_step_deg: float


@dataclass(frozen=True)
class Match:
    """A scan match: ``pose`` (3,) the matched world pose; ``score`` the fine score as a
    fraction of the points; ``second`` the best coarse score outside the exclusion zone
    over the best coarse score (1 = ambiguous); ``n_points`` the points used;
    ``second_across`` as ``second``, outside a band along the query's heading instead (low
    where only the along-track offset is ambiguous: a street of uniform facades)."""

    pose: np.ndarray
    score: float
    second: float
    n_points: int
    second_across: float = 1.0


def scan_points(
    ranges: np.ndarray,
    directions: np.ndarray,
    translation: np.ndarray,
    min_range: float,
    max_range: float,
    z_min: float = -np.inf,
    z_max: float = np.inf,
) -> list[np.ndarray]:
    """Each scan's valid returns as (P, 2) vehicle-frame points, as the engine extracts
    them (``kernels.scan_points_2d``). ranges: (S, B) m; directions: (B, 3) unit vectors in
    the vehicle frame; translation: (3,) lidar origin in the vehicle frame (m)."""
    if ranges.shape[0] == 0:
        return []
    tr = np.asarray(translation, dtype=np.float64)
    counts = np.zeros(ranges.shape[0], dtype=np.int64)
    # one compiled call for all the scans (a call per scan cost more than the points)
    packed = kernels.scan_points_rows(
        ranges, directions, tr, min_range, max_range, z_min, z_max, counts
    )
    return np.split(packed, np.cumsum(counts)[:-1])


@dataclass(frozen=True)
class KeyframeScans:
    """Keyframes with their scans: ``poses`` (K, 3) world poses [x, y, yaw] (m, rad),
    ``points[k]`` the (P_k, 2) vehicle-frame points of keyframe ``k`` (m), ``sensor_xy``
    (2,) the lidar origin in the vehicle frame (m)."""

    poses: np.ndarray
    points: Sequence[np.ndarray]
    sensor_xy: np.ndarray

    def at(self, poses: np.ndarray) -> KeyframeScans:
        """The same scans at other (K, 3) poses (a corrected trajectory)."""
        return KeyframeScans(poses, self.points, self.sensor_xy)


def build_grid(
    scans: KeyframeScans,
    resolution: float,
    nodes: Sequence[int] | np.ndarray | None = None,
    model: MapModel | None = None,
    tile_size: int = 64,
) -> TiledGrid:
    """A fresh occupancy grid with the scans of ``nodes`` (default all) ray traced from
    their poses. Also the final map of a corrected trajectory."""
    m = model or MapModel()
    grid = TiledGrid(resolution, tile_size)
    sxy = np.ascontiguousarray(np.asarray(scans.sensor_xy, dtype=np.float64)[:2])
    for k in range(len(scans.points)) if nodes is None else nodes:
        pts = scans.points[k]
        if pts.shape[0] == 0:
            continue
        pose = np.ascontiguousarray(scans.poses[k], dtype=np.float64)
        reach = float(np.sqrt((pts**2).sum(axis=1).max())) + 1.0
        grid.reserve(pose[0] - reach, pose[1] - reach, pose[0] + reach, pose[1] + reach)
        kernels.update_map(
            pose,
            np.ascontiguousarray(pts),
            sxy,
            grid.resolution,
            grid.shift,
            grid.table,
            grid.ty0,
            grid.tx0,
            grid.pool,
            grid.n_tiles_arr,
            m.log_odds_hit,
            m.log_odds_free,
            m.log_odds_clamp,
            m.free_stop,
        )
    return grid


def field_of(grid: TiledGrid, sigma: float, pad: int) -> likelihood.FieldWindow:
    """The likelihood field over the grid's tiles plus ``pad`` cells around them."""
    rows, cols = np.nonzero(grid.table >= 0)
    ts = grid.tile_size
    bounds = (
        int((grid.tx0 + cols.min()) * ts) - pad,
        int((grid.ty0 + rows.min()) * ts) - pad,
        int((grid.tx0 + cols.max() + 1) * ts) + pad,
        int((grid.ty0 + rows.max() + 1) * ts) + pad,
    )
    return likelihood.field_window(
        (grid.shift, grid.table, grid.ty0, grid.tx0, grid.pool), bounds, grid.resolution, sigma
    )


def yaw_table(half_deg: float, step_deg: float) -> np.ndarray:
    """Yaw offsets (rad), 0 first, then +-step, +-2 step ... up to +-half."""
    m = int(round(half_deg / step_deg))
    vals = [0.0]
    for q in range(1, m + 1):
        vals += [q * step_deg, -q * step_deg]
    return np.deg2rad(np.array(vals))


def search_grid(search: Search) -> tuple[int, np.ndarray]:
    """The search's half width in whole cells (at least 1) and its yaw offsets (rad)."""
    k = max(1, int(np.ceil(search.xy / search.resolution)))
    return k, yaw_table(search.yaw_deg, search.yaw_step_deg)


def correlate(
    window: likelihood.FieldWindow,
    search: Search,
    guess: np.ndarray,
    points: np.ndarray,
) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    """Correlative match of ``points`` from ``guess`` on ``window`` (a field of
    ``search.resolution`` cells padded by the search's half width plus 3 cells). Returns the
    refined pose, its score (sum of field values over the points), the (Y, W, W) score
    volume (rows: y offset, columns: x offset) and the (Y,) yaw offsets (rad)."""
    res = search.resolution
    k, yaw = search_grid(search)
    width = 2 * k + 1
    particle = np.asarray(guess, dtype=np.float64).reshape(1, 3).copy()
    scores = np.zeros((1, yaw.shape[0], width, width))
    best_score = np.zeros(1)
    best_offset = np.zeros((1, 3), dtype=np.int64)
    refined = np.zeros((1, 3))
    # one pose: on this thread (waking numba's workers would cost more than the scoring)
    likelihood.correlate_field_serial(
        particle,
        np.ascontiguousarray(points, dtype=np.float64),
        np.ones(points.shape[0], dtype=np.int32),
        yaw,
        likelihood.yaw_neighbours(yaw),
        k,
        res,
        window.field,
        window.ix0,
        window.iy0,
        np.zeros((yaw.shape[0], width, width)),
        np.zeros((0, yaw.shape[0])),
        scores,
        best_score,
        best_offset,
        refined,
    )
    return particle[0] + refined[0], float(best_score[0]), scores[0], yaw


def correlate_coarse(
    window: likelihood.FieldWindow,
    search: Search,
    guess: np.ndarray,
    points: np.ndarray,
    keep: float,
    dilated: np.ndarray | None = None,
) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    """``correlate`` by branch and bound (``match_pruned``): the same pose and score; the
    volume exact wherever it could exceed ``keep`` x the best and ``-inf`` elsewhere, which
    is all ``second_best`` and ``second_best_across`` need to be compared with ``keep``.
    ``dilated``: ``match_pruned.dilate(window.field, BLOCK)`` if the caller keeps it."""
    res = search.resolution
    k, yaw = search_grid(search)
    width = 2 * k + 1
    guess = np.asarray(guess, dtype=np.float64)
    scores = np.empty((yaw.shape[0], width, width))
    refined = np.zeros(3)
    best = match_pruned.correlate_pruned(
        guess,
        np.ascontiguousarray(points, dtype=np.float64),
        yaw,
        likelihood.yaw_neighbours(yaw),
        k,
        res,
        window.field,
        match_pruned.dilate(window.field, match_pruned.BLOCK) if dilated is None else dilated,
        window.ix0,
        window.iy0,
        keep,
        scores,
        refined,
    )
    return guess + refined, float(best), scores, yaw


def second_best(
    volume: np.ndarray, yaw: np.ndarray, resolution: float, excl: float, excl_yaw: float
) -> float:
    """Best score of ``volume`` (Y, W, W) farther than ``excl`` m (in x or y) or
    ``excl_yaw`` rad from its maximum (-inf if nothing is that far)."""
    j, a, b = np.unravel_index(int(np.argmax(volume)), volume.shape)
    width = volume.shape[1]
    ex = int(np.ceil(excl / resolution))
    rows = np.abs(np.arange(width) - a) <= ex
    cols = np.abs(np.arange(width) - b) <= ex
    near_yaw = np.abs(yaw - yaw[j]) <= excl_yaw
    keep = np.ones(volume.shape, dtype=bool)
    keep[np.ix_(near_yaw, rows, cols)] = False
    return float(volume[keep].max()) if keep.any() else -np.inf


def second_best_across(
    volume: np.ndarray,
    yaw: np.ndarray,
    resolution: float,
    excl: float,
    excl_yaw: float,
    heading: float,
) -> float:
    """Best score of ``volume`` (Y, W, W; rows y, columns x offsets, world frame) farther
    than ``excl`` m across ``heading`` (rad, world) from its maximum, or ``excl_yaw`` rad
    from it in yaw, at any offset along it (-inf if nothing is that far)."""
    j, a, b = np.unravel_index(int(np.argmax(volume)), volume.shape)
    k = (volume.shape[1] - 1) // 2
    offs = (np.arange(volume.shape[1]) - k) * resolution
    across = math.cos(heading) * offs[:, None] - math.sin(heading) * offs[None, :]  # (W_y, W_x)
    far = np.abs(across - across[a, b]) > excl
    keep = far[None, :, :] | (np.abs(yaw - yaw[j]) > excl_yaw)[:, None, None]
    return float(volume[keep].max()) if keep.any() else -np.inf


def match_covariance(
    volume: np.ndarray, yaw: np.ndarray, resolution: float, temperature: float
) -> np.ndarray:
    """(3, 3) covariance of a match's offset [dx, dy, dyaw] (world frame, m and rad): the
    moments of ``exp((score - best) / temperature)`` over the score volume (Y, W, W). A
    flat direction (a corridor) gets a large variance, bounded by the search window."""
    k = (volume.shape[1] - 1) // 2
    offs = (np.arange(volume.shape[1]) - k) * resolution
    w = fpmath.exp((volume - volume.max()) / temperature)
    w /= w.sum()
    grid_yaw, grid_y, grid_x = np.meshgrid(yaw, offs, offs, indexing="ij")
    o = np.stack([grid_x.ravel(), grid_y.ravel(), grid_yaw.ravel()], 1)
    wf = w.ravel()
    mu = wf @ o
    d = o - mu
    return (d * wf[:, None]).T @ d


class PlacedScans:
    """Keyframes' scans ``points[k]`` (P_k, 2, vehicle frame) placed in the world by
    ``poses`` (K, 3), each on its first use: the clouds of neighbouring keyframes share
    most of their scans. Threads may share one: two that place the same scan at once
    store the same array."""

    def __init__(self, poses: np.ndarray, points: Sequence[np.ndarray]) -> None:
        self.poses = poses
        self.points = points
        self._world: list[np.ndarray | None] = [None] * len(points)

    def world(self, q: int) -> np.ndarray:
        """(P_q, 2) scan ``q``'s points in the world frame, m."""
        placed = self._world[q]
        if placed is None:
            pts = self.points[q]
            placed = compose(self.poses[q], np.column_stack([pts, np.zeros(pts.shape[0])]))[:, :2]
            self._world[q] = placed
        return placed


def local_cloud(scans: PlacedScans, nodes: Sequence[int], centre: int, cell: float) -> np.ndarray:
    """The points of ``nodes`` in the frame of node ``centre``, one point per ``cell`` m
    cell (the first in node order): a query richer than one scan, of bounded size."""
    clouds = [scans.world(q) for q in nodes if scans.points[q].shape[0]]
    if not clouds:
        return np.zeros((0, 2))
    world = np.concatenate(clouds)
    pose = scans.poses[centre]
    # the angle's cosine and sine by numpy's, not the compiled kernel's, functions
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return _first_per_cell(world, float(pose[0]), float(pose[1]), float(c), float(s), cell)


@njit(cache=True, nogil=True)
def _first_per_cell(
    world: np.ndarray, x: float, y: float, c: float, s: float, cell: float
) -> np.ndarray:
    """(M, 2) the points ``world`` (N, 2) in the frame at (x, y) with yaw cosine ``c`` and
    sine ``s``, the first of each ``cell`` m cell, in order: one pass and a set (numpy's
    ``unique`` sorted the cell keys, 5x slower on a cloud of 7 scans; same bits)."""
    n = world.shape[0]
    local = np.empty((n, 2))
    kx = np.empty(n, np.int64)
    ky = np.empty(n, np.int64)
    for i in range(n):
        d0 = world[i, 0] - x
        d1 = world[i, 1] - y
        local[i, 0] = c * d0 + s * d1
        local[i, 1] = -s * d0 + c * d1
        kx[i] = np.int64(np.floor(local[i, 0] / cell))
        ky[i] = np.int64(np.floor(local[i, 1] / cell))
    x0, y0 = kx.min(), ky.min()
    span = ky.max() - y0 + 1
    seen = set()
    first = np.empty(n, np.int64)
    m = 0
    for i in range(n):
        key = (kx[i] - x0) * span + (ky[i] - y0)
        if key not in seen:
            seen.add(key)
            first[m] = i
            m += 1
    return local[first[:m]]


def path_cloud(
    scans: PlacedScans,
    dist: np.ndarray,
    centre: int,
    half: float,
    cell: float,
    max_points: int,
) -> np.ndarray:
    """``local_cloud`` of the keyframes within ``half`` m of path (``dist`` (K,)) of node
    ``centre``, evenly thinned (deterministically) to at most ``max_points``."""
    nodes = np.nonzero(np.abs(dist - dist[centre]) <= half)[0].tolist()
    cloud = local_cloud(scans, nodes, centre, cell)
    if cloud.shape[0] > max_points:
        cloud = cloud[np.linspace(0, cloud.shape[0] - 1, max_points).astype(np.int64)]
    return cloud


def match(
    coarse: likelihood.FieldWindow,
    fine: likelihood.FieldWindow,
    coarse_search: Search,
    fine_search: Search,
    guess: np.ndarray,
    points: np.ndarray,
    exclusion: float,
    exclusion_yaw: float,
    keep: float | None = None,
    dilated: np.ndarray | None = None,
) -> Match:
    """Coarse wide search on ``coarse`` then a fine one on ``fine`` around its best. With
    ``keep`` (the ambiguity threshold the match's ``second`` and ``second_across`` are
    compared with) the coarse search prunes by branch and bound: the same pose and score,
    and the same side of ``keep`` for both ratios (below it they may be lower); ``dilated``
    is the coarse field's dilation if the caller keeps one (``correlate_coarse``)."""
    n = points.shape[0]
    if keep is None:
        pose_c, best_c, vol, yaw = correlate(coarse, coarse_search, guess, points)
    else:
        pose_c, best_c, vol, yaw = correlate_coarse(
            coarse, coarse_search, guess, points, keep, dilated
        )
    second = second_best(vol, yaw, coarse_search.resolution, exclusion, exclusion_yaw)
    across = second_best_across(
        vol, yaw, coarse_search.resolution, exclusion, exclusion_yaw, float(guess[2])
    )
    pose_f, best_f, _, _ = correlate(fine, fine_search, pose_c, points)
    ratio = second / best_c if best_c > 0 else 1.0
    ratio_across = across / best_c if best_c > 0 else 1.0
    return Match(pose_f, best_f / max(n, 1), float(ratio), n, float(ratio_across))
