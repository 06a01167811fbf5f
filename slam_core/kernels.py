"""Compiled hot loops of the SLAM engine (numba): scan points, map correlation, ray tracing.

Map layout shared by every kernel (see ``slam_core.grid.TiledGrid``): the world cell of a
point is ``(ix, iy) = floor((x, y) / resolution)``; cells are grouped in square tiles of
``1 << shift`` cells; ``table[ty - ty0, tx - tx0]`` holds the id of the tile at tile
coordinates ``(tx, ty) = (ix >> shift, iy >> shift)`` in ``pool`` (-1: never seen), and
``pool[tile, iy & mask, ix & mask]`` holds the cell's log-odds (float32). A cell outside the
table or in an unseen tile is unknown (log-odds 0).

Parallel kernels give each particle its own output slice, so results do not depend on
thread scheduling; the map update is serial, so it is deterministic too.
"""

from __future__ import annotations

import numba
import numpy as np
from numba import njit, prange


@njit(cache=True, nogil=True)
def scan_points_2d(
    ranges: np.ndarray,
    directions: np.ndarray,
    translation: np.ndarray,
    min_range: float,
    max_range: float,
    z_min: float,
    z_max: float,
    out: np.ndarray,
) -> int:
    """Valid returns of one scan as 2D points in the vehicle frame; returns their count.

    ranges: (B,) float32 metres (0 or non-finite = no return). directions: (B, 3) unit beam
    directions in the vehicle frame (``R @ (cos a, sin a, 0)``). translation: (3,) lidar
    origin in the vehicle frame (m). A point ``r * d + T`` is kept when
    ``min_range <= r <= max_range`` and ``z_min <= z <= z_max``. out: (B, 2) float64, filled
    with the kept points' (x, y) in the vehicle frame, metres, in beam order.
    """
    n = 0
    for b in range(ranges.shape[0]):
        r = np.float64(ranges[b])
        if not (r >= min_range and r <= max_range):  # also drops NaN
            continue
        z = r * directions[b, 2] + translation[2]
        if z < z_min or z > z_max:
            continue
        out[n, 0] = r * directions[b, 0] + translation[0]
        out[n, 1] = r * directions[b, 1] + translation[1]
        n += 1
    return n


@njit(cache=True, nogil=True)
def scan_points_rows(
    ranges: np.ndarray,
    directions: np.ndarray,
    translation: np.ndarray,
    min_range: float,
    max_range: float,
    z_min: float,
    z_max: float,
    counts: np.ndarray,
) -> np.ndarray:
    """``scan_points_2d`` of every row of ``ranges`` (S, B): (total, 2) float64 vehicle-frame
    points, one scan after another; counts (S,) int64 gets each scan's count. Two passes
    (count, then fill), so nothing larger than the points is allocated."""
    scratch = np.empty((ranges.shape[1], 2))
    total = 0
    for i in range(ranges.shape[0]):
        counts[i] = scan_points_2d(
            ranges[i], directions, translation, min_range, max_range, z_min, z_max, scratch
        )
        total += counts[i]
    out = np.empty((total, 2))
    at = 0
    for i in range(ranges.shape[0]):
        n = scan_points_2d(
            ranges[i], directions, translation, min_range, max_range, z_min, z_max, out[at:]
        )
        at += n
    return out


@njit(cache=True, nogil=True, inline="always")
def _cell_value(
    ix: int,
    iy: int,
    shift: int,
    table: np.ndarray,
    ty0: int,
    tx0: int,
    pool: np.ndarray,
) -> float:
    mask = (1 << shift) - 1
    ty = (iy >> shift) - ty0
    tx = (ix >> shift) - tx0
    if ty < 0 or tx < 0 or ty >= table.shape[0] or tx >= table.shape[1]:
        return 0.0
    t = table[ty, tx]
    if t < 0:
        return 0.0
    return pool[t, iy & mask, ix & mask]


@njit(cache=True, nogil=True, inline="always")
def _tile_of(ix: int, iy: int, shift: int, table: np.ndarray, ty0: int, tx0: int) -> int:
    ty = (iy >> shift) - ty0
    tx = (ix >> shift) - tx0
    if ty < 0 or tx < 0 or ty >= table.shape[0] or tx >= table.shape[1]:
        return -1
    return table[ty, tx]


@njit(cache=True, nogil=True, inline="always")
def _window_counts(
    px: float,
    py: float,
    yaw: float,
    points: np.ndarray,
    inv_res: float,
    x_off: int,
    y_off: int,
    half: int,
    shift: int,
    table: np.ndarray,
    ty0: int,
    tx0: int,
    pool: np.ndarray,
    acc: np.ndarray,
    support: np.ndarray,
) -> None:
    """Add to acc (W * W,) int32 (row-major [a, b]), W = 2 half + 1, the counts of points
    on occupied cells (times 65536) plus on known cells, seen from (px, py, yaw) shifted by
    (x_off + b - half, y_off + a - half) cells for entry [a, b]. At most 65535 points.
    Points with ``support[p] == 0`` are left out."""
    width = 2 * half + 1
    size = 1 << shift
    mask = size - 1
    c = np.cos(yaw)
    s = np.sin(yaw)
    for p in range(points.shape[0]):
        if support[p] == 0:
            continue
        wx = px + c * points[p, 0] - s * points[p, 1]
        wy = py + s * points[p, 0] + c * points[p, 1]
        x_lo = int(np.floor(wx * inv_res)) + x_off - half
        y_lo = int(np.floor(wy * inv_res)) + y_off - half
        # The window spans at most 2 x 2 tiles (width <= tile size): look them up once.
        lx = x_lo & mask
        ly = y_lo & mask
        split_b = min(width, size - lx)  # columns in the left tile
        split_a = min(width, size - ly)  # rows in the lower tile
        t00 = _tile_of(x_lo, y_lo, shift, table, ty0, tx0)
        t01 = _tile_of(x_lo + width - 1, y_lo, shift, table, ty0, tx0)
        t10 = _tile_of(x_lo, y_lo + width - 1, shift, table, ty0, tx0)
        t11 = _tile_of(x_lo + width - 1, y_lo + width - 1, shift, table, ty0, tx0)
        if t00 < 0 and t01 < 0 and t10 < 0 and t11 < 0:
            continue
        for a in range(width):
            if a < split_a:
                left, right, row = t00, t01, ly + a
            else:
                left, right, row = t10, t11, ly + a - size
            # One counter per offset: occupied in the high 16 bits, known in the low 16.
            if left >= 0:
                for b in range(split_b):
                    v = pool[left, row, lx + b]
                    acc[a * width + b] += (np.int32(v > 0.0) << 16) + np.int32(v != 0.0)
            if right >= 0:
                for b in range(split_b, width):
                    v = pool[right, row, lx + b - size]
                    acc[a * width + b] += (np.int32(v > 0.0) << 16) + np.int32(v != 0.0)


def correlation_scratch(n_particles: int, k: int) -> np.ndarray:
    """(N, L) int32 work space of ``correlate``: rows far enough apart in memory that
    threads never write the same cache line."""
    width = 2 * k + 1
    length = ((width * width + 32 + 15) // 16 + 1) * 16
    return np.zeros((n_particles, length), dtype=np.int32)


@njit(cache=True, nogil=True)
def support_mask(
    pose: np.ndarray,
    points: np.ndarray,
    resolution: float,
    shift: int,
    table: np.ndarray,
    ty0: int,
    tx0: int,
    pool: np.ndarray,
    out: np.ndarray,
) -> int:
    """Mark the scan points that fall on known cells (log-odds != 0) from ``pose``.

    pose: (3,) reference pose [x, y, yaw] (world, m, rad); points: (P, 2) vehicle frame
    (m); out: (P,) int32, 1 = known, else 0. Returns the number of known points. Scoring
    every particle on this one set keeps points beyond the edge of the map (the street
    ahead) from rewarding particles and offsets that pull the scan back onto the seen part.
    """
    c = np.cos(pose[2])
    s = np.sin(pose[2])
    inv_res = 1.0 / resolution
    n = 0
    for p in range(points.shape[0]):
        wx = pose[0] + c * points[p, 0] - s * points[p, 1]
        wy = pose[1] + s * points[p, 0] + c * points[p, 1]
        v = _cell_value(
            int(np.floor(wx * inv_res)), int(np.floor(wy * inv_res)), shift, table, ty0, tx0, pool
        )
        out[p] = v != 0.0
        n += out[p]
    return n


# Over 80 lines on purpose: one compiled loop nest; split, numba would call per point.
@njit(cache=True, parallel=True, nogil=True)
def correlate(
    particles: np.ndarray,
    points: np.ndarray,
    yaw_offsets: np.ndarray,
    k: int,
    resolution: float,
    shift: int,
    table: np.ndarray,
    ty0: int,
    tx0: int,
    pool: np.ndarray,
    prior: np.ndarray,
    support: np.ndarray,
    best_score: np.ndarray,
    best_offset: np.ndarray,
    scratch: np.ndarray,
    yaw_penalty: np.ndarray,
) -> None:
    """Best map correlation of the scan around each particle, and where it is.

    particles: (N, 3) poses [x, y, yaw] in the world frame (m, rad). points: (P, 2) scan
    points in the vehicle frame (m). yaw_offsets: (Y,) rad, ``yaw_offsets[0] == 0``.
    Coarse to fine: all ``(2k+1)^2`` xy offsets (whole cells) at yaw offset 0, then the
    3 x 3 xy offsets around the best of those at every other yaw offset.

    The score of an offset is the number of points on occupied cells (log-odds > 0) minus
    ``prior[j, dy + k, dx + k]`` (a (Y, 2k+1, 2k+1) penalty on the offset) minus
    ``yaw_penalty[n, j]`` ((N, Y) float64, or (0, Y): none; a per-particle penalty on the
    particle's heading after yaw offset j, e.g. a heading prior from the gyro). Only points with
    ``support[p] != 0`` ((P,) int32) count: the same points for every particle and offset
    (see ``support_mask``).
    Outputs:
    best_score (N,) float64; best_offset (N, 3) int64 [dx cells, dy cells, yaw index].
    Ties go to the first offset in scan order among equal scores, with yaw offset 0 first.
    scratch: (N, L) int32 work space from ``correlation_scratch(N, k)``.
    """
    n_particles = particles.shape[0]
    n_yaw = yaw_offsets.shape[0]
    width = 2 * k + 1
    inv_res = 1.0 / resolution
    per_particle = yaw_penalty.shape[0] > 0
    for n in prange(n_particles):
        px = particles[n, 0]
        py = particles[n, 1]
        # Per-particle scratch rows, padded apart: private counters on separate cache
        # lines (counters allocated inside the loop false-share between threads).
        acc = scratch[n, : width * width]
        acc[:] = 0
        _window_counts(
            px, py, particles[n, 2], points, inv_res, 0, 0, k, shift, table, ty0, tx0, pool, acc,
            support,
        )  # fmt: skip
        top = -np.inf
        bx = 0
        by = 0
        pen0 = yaw_penalty[n, 0] if per_particle else 0.0
        for a in range(width):
            for b in range(width):
                v = (acc[a * width + b] >> 16) - prior[0, a, b] - pen0
                if v > top:
                    top = v
                    bx = b - k
                    by = a - k
        cx = bx
        cy = by
        bj = 0
        acc3 = scratch[n, width * width + 16 : width * width + 25]
        for j in range(1, n_yaw):
            penj = yaw_penalty[n, j] if per_particle else 0.0
            acc3[:] = 0
            _window_counts(
                px, py, particles[n, 2] + yaw_offsets[j], points, inv_res, cx, cy, 1, shift,
                table, ty0, tx0, pool, acc3, support,
            )  # fmt: skip
            for a in range(3):
                for b in range(3):
                    ox = cx + b - 1
                    oy = cy + a - 1
                    if abs(ox) > k or abs(oy) > k:
                        continue
                    v = float(acc3[a * 3 + b] >> 16)
                    v -= prior[j, oy + k, ox + k] + penj
                    if v > top:
                        top = v
                        bx = ox
                        by = oy
                        bj = j
        best_score[n] = top
        best_offset[n, 0] = bx
        best_offset[n, 1] = by
        best_offset[n, 2] = bj


# Over 80 lines on purpose: one compiled loop nest; split, numba would call per point.
@njit(cache=True, nogil=True)
def update_map(
    pose: np.ndarray,
    points: np.ndarray,
    sensor_xy: np.ndarray,
    resolution: float,
    shift: int,
    table: np.ndarray,
    ty0: int,
    tx0: int,
    pool: np.ndarray,
    n_tiles: np.ndarray,
    log_odds_hit: float,
    log_odds_free: float,
    clamp: float,
    free_stop: float = 0.0,
) -> int:
    """Trace every beam into the map: free along the Bresenham line, hit at its end.

    pose: (3,) [x, y, yaw] vehicle pose in the world frame (m, rad). points: (P, 2) scan
    end points in the vehicle frame (m). sensor_xy: (2,) lidar origin in the vehicle frame
    (m), where every ray starts. Cells the line from the sensor cell to the end cell passes
    (end excluded) get ``-log_odds_free``; the end cell gets ``+log_odds_hit``; values are
    clamped to ``+-clamp``. Unseen tiles on the way are allocated from ``pool`` (n_tiles:
    (1,) int64 counter of used tiles, updated in place). Returns the number of cells that
    could not be written (outside the table or the pool: the caller reserves room first,
    so this is 0 unless it did not).

    free_stop (m, 0: off): incidence-aware misses. A beam that grazes a surface crosses the
    surface's own cells for a long way before its end, so each far hit would erase the
    wall just before it. The surface direction at a point is the line through its
    neighbouring end points (``_surface_sine``); the free trace stops ``free_stop /
    sin(incidence)`` metres short of the end (at most the whole beam), i.e. once the ray
    is within ``free_stop`` of the surface.
    """
    c = np.cos(pose[2])
    s = np.sin(pose[2])
    inv_res = 1.0 / resolution
    mask = (1 << shift) - 1
    th = table.shape[0]
    tw = table.shape[1]
    capacity = pool.shape[0]
    ox = pose[0] + c * sensor_xy[0] - s * sensor_xy[1]
    oy = pose[1] + s * sensor_xy[0] + c * sensor_xy[1]
    x0 = int(np.floor(ox * inv_res))
    y0 = int(np.floor(oy * inv_res))
    dropped = 0
    for p in range(points.shape[0]):
        wx = pose[0] + c * points[p, 0] - s * points[p, 1]
        wy = pose[1] + s * points[p, 0] + c * points[p, 1]
        x1 = int(np.floor(wx * inv_res))
        y1 = int(np.floor(wy * inv_res))
        dx = abs(x1 - x0)
        dy = -abs(y1 - y0)
        sx = 1 if x0 < x1 else -1
        sy = 1 if y0 < y1 else -1
        err = dx + dy
        x = x0
        y = y0
        n_steps = max(dx, -dy)
        # Steps of the trace that are cleared: all but the end, or fewer near a surface.
        free_steps = n_steps
        if free_stop > 0.0 and n_steps > 0:
            length = np.hypot(wx - ox, wy - oy)
            stop = free_stop / _surface_sine(points, p, sensor_xy, length)
            free_steps = n_steps - int(np.ceil(min(stop, length) / length * n_steps))
        cur_tx = -(1 << 62)  # tile of the previous cell: look the table up only on change
        cur_ty = -(1 << 62)
        t = -1
        for step in range(n_steps + 1):
            tx = x >> shift
            ty = y >> shift
            if tx != cur_tx or ty != cur_ty:
                cur_tx = tx
                cur_ty = ty
                r = ty - ty0
                q = tx - tx0
                if r < 0 or q < 0 or r >= th or q >= tw:
                    t = -1
                else:
                    t = table[r, q]
                    if t < 0 and n_tiles[0] < capacity:
                        t = n_tiles[0]
                        table[r, q] = t
                        n_tiles[0] = t + 1
            last = x == x1 and y == y1
            if t < 0:
                dropped += 1
            elif last:
                pool[t, y & mask, x & mask] = min(pool[t, y & mask, x & mask] + log_odds_hit, clamp)
            elif step < free_steps:
                pool[t, y & mask, x & mask] = max(
                    pool[t, y & mask, x & mask] - log_odds_free, -clamp
                )
            if last:
                break
            e2 = 2 * err
            if e2 >= dy:
                err += dy
                x += sx
            if e2 <= dx:
                err += dx
                y += sy
    return dropped


@njit(cache=True, nogil=True, inline="always")
def _surface_sine(points: np.ndarray, p: int, sensor_xy: np.ndarray, length: float) -> float:
    """Sine of the angle between beam ``p`` and the surface it ends on (vehicle frame).

    The surface direction is the chord between the neighbouring end points (in beam
    order) that lie within ``max(1 m, 0.2 x range)`` of point ``p``: a wall seen at a
    grazing angle spaces its points far apart. Without a near neighbour, 1 (head-on).
    """
    reach2 = max(1.0, 0.2 * length) ** 2
    ax = points[p, 0]
    ay = points[p, 1]
    bx = ax
    by = ay
    if p > 0 and (points[p - 1, 0] - ax) ** 2 + (points[p - 1, 1] - ay) ** 2 <= reach2:
        ax = points[p - 1, 0]
        ay = points[p - 1, 1]
    n = points.shape[0]
    if p + 1 < n and (points[p + 1, 0] - bx) ** 2 + (points[p + 1, 1] - by) ** 2 <= reach2:
        bx = points[p + 1, 0]
        by = points[p + 1, 1]
    tx = bx - ax
    ty = by - ay
    tn = np.hypot(tx, ty)
    if tn == 0.0:
        return 1.0
    ux = points[p, 0] - sensor_xy[0]
    uy = points[p, 1] - sensor_xy[1]
    un = np.hypot(ux, uy)
    if un == 0.0:
        return 1.0
    return max(abs(ux * ty - uy * tx) / (un * tn), 1e-3)


def set_threads(n: int | None) -> None:
    """Use ``n`` numba threads for the parallel kernels (None: all cores)."""
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS if n is None else n)  # type: ignore[attr-defined]
