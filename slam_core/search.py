"""Branch-and-bound scan matching: the answer of ``kernels.correlate`` with fewer lookups.

``kernels.correlate`` counts every scan point on every one of the ``(2k+1)^2`` xy offsets
at yaw offset 0, then the 3 x 3 offsets around the best at each other yaw offset. This
module returns the same best score and offset for every particle (the same floats and the
same ties) but skips offsets that provably cannot win, in the manner of Cartographer's
real-time correlative matcher (Olson 2009; Hess et al. 2016):

* The xy window is cut into blocks of 3 x 3 offsets. A block's score is bounded by the
  count of points whose cell is occupied **anywhere in the block** (one lookup per point
  in a 3 x 3 max-dilated map, the one level of the map pyramid this window needs) minus
  the smallest prior penalty in the block; and, before any lookup, by the number of
  points minus that penalty. Blocks are visited in order of that smallest penalty, the
  one around the predicted pose first, and only blocks whose bound reaches the best score
  so far are counted exactly.
* Each yaw offset's 3 x 3 offsets are one block, bounded the same way.

The strong Gaussian prior on the offset (``offset_sigma``) makes most blocks hopeless
once the centre is counted. The map cells each point can reach are first copied into a
small dense patch per point (occupied bit and its dilation), shared by every particle,
so the scoring loops read bytes instead of walking the tile table.

Supported observation models: the counts (``'occupied'``, ``'known'``); the likelihood
field (``'field'``) is scored by ``slam_core.likelihood`` as before.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from slam_core import kernels

# Dense patches larger than this (cells per point) mean the particles are spread far
# apart; the exhaustive kernel is then cheaper than building them (same answer).
MAX_PATCH_CELLS = 64 * 64
# Margin below which a bound is not trusted to prune (float rounding of score sums).
_MARGIN = 1e-9


@njit(cache=True, nogil=True)
def _point_cells(
    particles: np.ndarray,
    points: np.ndarray,
    index: np.ndarray,
    yaw_offsets: np.ndarray,
    inv_res: float,
    cells: np.ndarray,
) -> None:
    """cells (N, Y, M, 2) int32: cell [ix, iy] of support point ``index[m]`` seen from
    particle n turned by yaw offset j, computed as ``kernels._window_counts`` does."""
    for n in range(particles.shape[0]):
        for j in range(yaw_offsets.shape[0]):
            yaw = particles[n, 2] if j == 0 else particles[n, 2] + yaw_offsets[j]
            c = np.cos(yaw)
            s = np.sin(yaw)
            for m in range(index.shape[0]):
                p = index[m]
                wx = particles[n, 0] + c * points[p, 0] - s * points[p, 1]
                wy = particles[n, 1] + s * points[p, 0] + c * points[p, 1]
                cells[n, j, m, 0] = int(np.floor(wx * inv_res))
                cells[n, j, m, 1] = int(np.floor(wy * inv_res))


@njit(cache=True, nogil=True)
def _patch_origins(cells: np.ndarray, reach: int, origin: np.ndarray) -> tuple[int, int]:
    """origin (M, 2) int32: lower-left cell of each point's patch, ``reach`` cells beyond
    the lowest cell any particle and yaw offset put it in; returns the patch (height,
    width) that holds every point's cells plus ``reach`` on each side."""
    height = 0
    width = 0
    for m in range(cells.shape[2]):
        x_lo = cells[0, 0, m, 0]
        x_hi = x_lo
        y_lo = cells[0, 0, m, 1]
        y_hi = y_lo
        for n in range(cells.shape[0]):
            for j in range(cells.shape[1]):
                x_lo = min(x_lo, cells[n, j, m, 0])
                x_hi = max(x_hi, cells[n, j, m, 0])
                y_lo = min(y_lo, cells[n, j, m, 1])
                y_hi = max(y_hi, cells[n, j, m, 1])
        origin[m, 0] = x_lo - reach
        origin[m, 1] = y_lo - reach
        width = max(width, x_hi - x_lo + 2 * reach + 1)
        height = max(height, y_hi - y_lo + 2 * reach + 1)
    return height, width


@njit(cache=True, nogil=True)
def _fill_patches(
    origin: np.ndarray,
    shift: int,
    table: np.ndarray,
    ty0: int,
    tx0: int,
    pool: np.ndarray,
    occ: np.ndarray,
    dil: np.ndarray,
) -> None:
    """occ (M, H, W) uint8: 1 where the map cell ``origin[m] + (col, row)`` is occupied
    (log-odds > 0); dil: its maximum over the 3 x 3 cells around (border rows and columns
    left 0: never read)."""
    height = occ.shape[1]
    width = occ.shape[2]
    for m in range(occ.shape[0]):
        for r in range(height):
            for q in range(width):
                v = kernels._cell_value(
                    origin[m, 0] + q, origin[m, 1] + r, shift, table, ty0, tx0, pool
                )
                occ[m, r, q] = v > 0.0
        for r in range(1, height - 1):
            for q in range(1, width - 1):
                top = 0
                for e in range(-1, 2):
                    top = max(top, occ[m, r + e, q - 1], occ[m, r + e, q], occ[m, r + e, q + 1])
                dil[m, r, q] = top


@njit(cache=True, nogil=True, inline="always")
def _bases(
    cells: np.ndarray, n: int, j: int, origin: np.ndarray, height: int, width: int, out: np.ndarray
) -> None:
    """out (M,) int64: flat index in the (M, H, W) patches of each point's cell (particle
    n, yaw offset j); offset (dx, dy) is then ``out + dy * W + dx``."""
    for m in range(out.shape[0]):
        row = cells[n, j, m, 1] - origin[m, 1]
        out[m] = (m * height + row) * width + cells[n, j, m, 0] - origin[m, 0]


@njit(cache=True, nogil=True, inline="always")
def _count(flat: np.ndarray, base: np.ndarray, shift: int) -> int:
    """Sum of ``flat`` (a patch array, raveled) at each point's cell moved by ``shift``:
    the count of points on occupied cells (``occ``), or with an occupied cell in the
    3 x 3 around (``dil``: a bound on each offset of that block)."""
    total = 0
    for m in range(base.shape[0]):
        total += flat[base[m] + shift]
    return total


@njit(cache=True, nogil=True)
def blocks_each_side(k: int) -> int:
    """Blocks of 3 offsets each side of the centre block that cover offsets +-k."""
    return (k + 1) // 3


@njit(cache=True, nogil=True)
def block_centres(k: int) -> np.ndarray:
    """(B, 2) int64 [dx, dy] centres of the 3 x 3 blocks of offsets that tile +-k."""
    m = blocks_each_side(k)
    side = 2 * m + 1
    out = np.zeros((side * side, 2), dtype=np.int64)
    for by in range(-m, m + 1):
        for bx in range(-m, m + 1):
            out[(by + m) * side + bx + m, 0] = 3 * bx
            out[(by + m) * side + bx + m, 1] = 3 * by
    return out


@njit(cache=True, nogil=True)
def offset_order(prior: np.ndarray, k: int) -> np.ndarray:
    """(W * W, 4) int64 rows [dx, dy, block, scan index] of the xy offsets at yaw offset 0,
    W = 2k + 1, by increasing prior penalty (ties: scan order); ``block`` indexes
    ``block_centres(k)``, the 3 x 3 block that holds the offset."""
    width = 2 * k + 1
    m = blocks_each_side(k)
    side = 2 * m + 1
    rows = np.zeros((width * width, 4), dtype=np.int64)
    key = np.zeros(width * width)
    for dy in range(-k, k + 1):
        for dx in range(-k, k + 1):
            i = (dy + k) * width + dx + k
            rows[i, 0] = dx
            rows[i, 1] = dy
            rows[i, 2] = ((dy + 1) // 3 + m) * side + (dx + 1) // 3 + m
            rows[i, 3] = i
            key[i] = prior[0, dy + k, dx + k]
    return rows[np.argsort(key, kind="mergesort")]


@njit(cache=True, nogil=True, inline="always")
def _hopeless(top: float, bound: float) -> bool:
    """The bound is below the best so far by more than float rounding could explain."""
    return top > bound + _MARGIN * (1.0 + abs(bound))


@njit(cache=True, nogil=True)
def _search(
    cells: np.ndarray,
    origin: np.ndarray,
    occ: np.ndarray,
    dil: np.ndarray,
    order: np.ndarray,
    centres: np.ndarray,
    k: int,
    prior: np.ndarray,
    yaw_penalty: np.ndarray,
    best_score: np.ndarray,
    best_offset: np.ndarray,
    lookups: np.ndarray,
) -> None:
    """Per particle, the best offset as ``kernels.correlate`` finds it; lookups (N,) int64
    gets the patch cells read.

    Offsets are visited by increasing prior penalty. One is counted only if two bounds on
    its score reach the best so far: every point on an occupied cell, then the points with
    an occupied cell anywhere in its 3 x 3 block (the dilated patch, counted once per
    block). Ties keep the offset ``kernels.correlate`` meets first (its scan order)."""
    n_yaw = cells.shape[1]
    n_points = cells.shape[2]
    width = 2 * k + 1
    per_particle = yaw_penalty.shape[0] > 0
    p_h = occ.shape[1]
    p_w = occ.shape[2]
    occ_flat = occ.ravel()
    dil_flat = dil.ravel()
    for n in range(cells.shape[0]):
        base = np.empty(n_points, dtype=np.int64)
        _bases(cells, n, 0, origin, p_h, p_w, base)
        block_count = np.full(centres.shape[0], -1, dtype=np.int64)
        reads = 0
        top = -np.inf
        best_key = width * width
        bx = 0
        by = 0
        bj = 0
        pen0 = yaw_penalty[n, 0] if per_particle else 0.0
        for i in range(order.shape[0]):
            dx = order[i, 0]
            dy = order[i, 1]
            pri = prior[0, dy + k, dx + k]
            if _hopeless(top, n_points - pri - pen0):
                break  # sorted by penalty: every later bound is lower still
            blk = order[i, 2]
            if i > 0:
                if block_count[blk] < 0:
                    block_count[blk] = _count(
                        dil_flat, base, centres[blk, 1] * p_w + centres[blk, 0]
                    )
                    reads += n_points
                if _hopeless(top, block_count[blk] - pri - pen0):
                    continue
            v = _count(occ_flat, base, dy * p_w + dx) - pri - pen0
            reads += n_points
            if v > top or (v == top and order[i, 3] < best_key):
                top = v
                best_key = order[i, 3]
                bx = dx
                by = dy
        cx = bx
        cy = by
        # Other yaw offsets: the 3 x 3 around the yaw-0 best in kernels.correlate's order
        # (after all of yaw 0, so a tie never displaces the best).
        for j in range(1, n_yaw):
            penj = yaw_penalty[n, j] if per_particle else 0.0
            dilated = -1
            for a in range(3):
                for b in range(3):
                    ox = cx + b - 1
                    oy = cy + a - 1
                    if abs(ox) > k or abs(oy) > k:
                        continue
                    low = prior[j, oy + k, ox + k] + penj
                    if _hopeless(top, n_points - low):
                        continue
                    if dilated < 0:
                        _bases(cells, n, j, origin, p_h, p_w, base)
                        dilated = _count(dil_flat, base, cy * p_w + cx)
                        reads += n_points
                    if _hopeless(top, dilated - low):
                        continue
                    v = float(_count(occ_flat, base, oy * p_w + ox))
                    v -= low
                    reads += n_points
                    if v > top:
                        top = v
                        bx = ox
                        by = oy
                        bj = j
        best_score[n] = top
        best_offset[n, 0] = bx
        best_offset[n, 1] = by
        best_offset[n, 2] = bj
        lookups[n] = reads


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
) -> int:
    """``kernels.correlate`` by branch and bound: same arguments, same outputs (best_score
    (N,) float64, best_offset (N, 3) int64 [dx cells, dy cells, yaw index]), bit for bit.

    Returns the number of map cells read (patch cells filled plus patch cells scored),
    the figure to set beside the exhaustive kernel's ``points x ((2k+1)^2 + 9 (Y-1))``
    per particle.
    """
    index = np.flatnonzero(support[: points.shape[0]]).astype(np.int64)
    n = particles.shape[0]
    n_yaw = yaw_offsets.shape[0]
    cells = np.empty((n, n_yaw, index.shape[0], 2), dtype=np.int32)
    _point_cells(particles, points, index, yaw_offsets, 1.0 / resolution, cells)
    # cells each side of a point's cells: the block offsets and the yaw blocks' centres
    # plus one for the dilation
    reach = max(3 * blocks_each_side(k), k) + 1
    origin = np.empty((index.shape[0], 2), dtype=np.int32)
    height, width = _patch_origins(cells, reach, origin) if index.shape[0] else (0, 0)
    if height * width > MAX_PATCH_CELLS:
        kernels.correlate(
            particles, points, yaw_offsets, k, resolution, shift, table, ty0, tx0, pool,
            prior, support, best_score, best_offset, scratch, yaw_penalty,
        )  # fmt: skip
        return int(index.shape[0]) * n * ((2 * k + 1) ** 2 + 9 * (n_yaw - 1))
    occ = np.empty((index.shape[0], height, width), dtype=np.uint8)
    dil = np.zeros_like(occ)
    if index.shape[0]:
        _fill_patches(origin, shift, table, ty0, tx0, pool, occ, dil)
    lookups = np.zeros(n, dtype=np.int64)
    _search(
        cells, origin, occ, dil, offset_order(prior, k), block_centres(k), k, prior,
        yaw_penalty, best_score, best_offset, lookups,
    )  # fmt: skip
    return int(lookups.sum()) + occ.size
