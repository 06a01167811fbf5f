"""Likelihood-field observation model: a smooth score of a scan against the map.

The paper's correlation counts scan points that land on occupied cells. On real scans
(noise of a few centimetres, glass, clutter) and at fine cells that count is spiky: a
wall point one cell off scores nothing, so nearby particles get very different weights
for no reason and the best offset jumps between cells. The likelihood field (Thrun et al.,
Probabilistic Robotics ch. 6.4) scores each point by ``exp(-d^2 / (2 sigma^2))``, ``d``
the distance from the point to the nearest occupied cell: smooth in the pose, so offsets
can be compared and refined below a cell.

Per correlation update the engine copies the window of the map the scan can reach into a
dense array (``occupied_window``), turns it into the field with OpenCV's exact distance
transform (``field_window``) and scores every particle's offsets on it with bilinear
interpolation (``correlate_field``). Pure functions of their inputs: the same inputs give
the same outputs bit for bit, whatever the thread schedule (one output slice per particle).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit, prange

from slam_core import fpmath


@dataclass(frozen=True)
class FieldWindow:
    """A dense likelihood field over cells ``[ix0, ix0 + W) x [iy0, iy0 + H)``.

    ``field``: (H, W) float32, row = ``iy - iy0``, column = ``ix - ix0``, values in [0, 1]
    sampled at cell centres.
    """

    field: np.ndarray
    ix0: int
    iy0: int


@njit(cache=True, nogil=True)
def occupied_window(
    shift: int,
    table: np.ndarray,
    ty0: int,
    tx0: int,
    pool: np.ndarray,
    ix0: int,
    iy0: int,
    out: np.ndarray,
) -> int:
    """Fill ``out`` (H, W) uint8 with 0 where cell ``(ix0 + c, iy0 + r)`` is occupied
    (log-odds > 0) and 1 elsewhere (free or unknown); returns the number of occupied cells.
    Map layout as in ``slam_core.kernels``."""
    h, w = out.shape
    size = 1 << shift
    mask = size - 1
    n_occ = 0
    out[:, :] = 1
    for r in range(h):
        iy = iy0 + r
        ty = (iy >> shift) - ty0
        if ty < 0 or ty >= table.shape[0]:
            continue
        row = iy & mask
        c = 0
        while c < w:
            ix = ix0 + c
            tx = (ix >> shift) - tx0
            run = min(w - c, size - (ix & mask))  # cells of this row in the same tile
            if 0 <= tx < table.shape[1]:
                t = table[ty, tx]
                if t >= 0:
                    col = ix & mask
                    for q in range(run):
                        if pool[t, row, col + q] > 0.0:
                            out[r, c + q] = 0
                            n_occ += 1
            c += run
    return n_occ


def field_window(
    grid_arrays: tuple[int, np.ndarray, int, int, np.ndarray],
    bounds: tuple[int, int, int, int],
    resolution: float,
    sigma: float,
) -> FieldWindow:
    """The likelihood field of the map over cell bounds ``(ix0, iy0, ix1, iy1)`` (ends
    excluded): ``exp(-d^2 / (2 sigma^2))`` with ``d`` the exact Euclidean distance (m) from
    a cell centre to the nearest occupied cell centre; 0 everywhere when none is occupied.

    grid_arrays: ``(shift, table, ty0, tx0, pool)`` of a ``TiledGrid``.
    """
    shift, table, ty0, tx0, pool = grid_arrays
    ix0, iy0, ix1, iy1 = bounds
    mask = np.empty((max(iy1 - iy0, 1), max(ix1 - ix0, 1)), dtype=np.uint8)
    if occupied_window(shift, table, ty0, tx0, pool, ix0, iy0, mask) == 0:
        return FieldWindow(np.zeros(mask.shape, dtype=np.float32), ix0, iy0)
    dist = cv2.distanceTransform(mask, cv2.DIST_L2, cv2.DIST_MASK_PRECISE).ravel()
    # Beyond 4 sigma the field is < 3e-4: write exact zeros there (cheaper, and the sum
    # of a far-off scan is 0, not rounding noise).
    cut = np.float32(4.0 * sigma / resolution)
    # OpenCV's square root of the exact squared distance differs by an ulp from process to
    # process (its SIMD path depends on where its buffers land; seen on 14 of 896 windows
    # of a CARMEN back end), which broke the same-bytes rule. The squared distance between
    # cell centres is an integer: round it and take numpy's correctly rounded square root,
    # on the cells that can be within the cutoff (one cell of margin: a cell OpenCV puts
    # at cut + 1 or more has an integer squared distance above cut^2).
    cells = np.flatnonzero(dist < cut + np.float32(1.0))
    d = np.sqrt(np.rint(np.square(dist[cells], dtype=np.float64))).astype(np.float32)
    near = d < cut
    d = d[near]
    scale = np.float32(-0.5 * (resolution / sigma) ** 2)
    field = np.zeros(mask.size, dtype=np.float32)
    field[cells[near]] = fpmath.exp((scale * d * d).astype(np.float64))
    return FieldWindow(field.reshape(mask.shape), ix0, iy0)


@njit(cache=True, nogil=True, inline="always")
def place(
    x: float,
    y: float,
    c: float,
    s: float,
    px: float,
    py: float,
    inv_res: float,
    ix0: int,
    iy0: int,
    k: int,
) -> tuple[float, float, int, int]:
    """Scan point (px, py) on the pose (x, y) with yaw cosine ``c`` and sine ``s``, in a
    window of ``1 / inv_res`` m cells starting at cell (ix0, iy0): its bilinear fractions
    (fx, fy) and the window cell (row, column) it reads at a search's first offset, ``k``
    cells down and left. Shared by every field correlation, which must agree to the bit."""
    wx = x + c * px - s * py
    wy = y + s * px + c * py
    # continuous cell coordinates relative to the cell centres of the window
    u = wx * inv_res - 0.5 - ix0
    v = wy * inv_res - 0.5 - iy0
    cu = int(np.floor(u))
    cv = int(np.floor(v))
    return u - cu, v - cv, cv - k, cu - k


@njit(cache=True, nogil=True, inline="always")
def bilinear(field: np.ndarray, r: int, q: int, fx: float, fy: float) -> float:
    """The field between cells (r, q) and (r + 1, q + 1) at fractions (fx, fy)."""
    f0 = field[r, q] + fx * (field[r, q + 1] - field[r, q])
    f1 = field[r + 1, q] + fx * (field[r + 1, q + 1] - field[r + 1, q])
    return f0 + fy * (f1 - f0)


# Over 80 lines on purpose: one compiled loop nest; split, numba would call per point.
@njit(cache=True, nogil=True)
def _correlate_one(
    n: int,
    particles: np.ndarray,
    points: np.ndarray,
    support: np.ndarray,
    yaw_offsets: np.ndarray,
    yaw_neighbours: np.ndarray,
    k: int,
    resolution: float,
    field: np.ndarray,
    ix0: int,
    iy0: int,
    prior: np.ndarray,
    yaw_penalty: np.ndarray,
    scores: np.ndarray,
    best_score: np.ndarray,
    best_offset: np.ndarray,
    refined: np.ndarray,
) -> None:
    """``correlate_field`` for particle ``n``."""
    n_yaw = yaw_offsets.shape[0]
    width = 2 * k + 1
    inv_res = 1.0 / resolution
    h, w = field.shape
    per_particle = yaw_penalty.shape[0] > 0
    sc = scores[n]
    sc[:, :, :] = 0.0
    for j in range(n_yaw):
        yaw = particles[n, 2] + yaw_offsets[j]
        c = np.cos(yaw)
        s = np.sin(yaw)
        for p in range(points.shape[0]):
            if support[p] == 0:
                continue
            fx, fy, row0, col0 = place(
                particles[n, 0], particles[n, 1], c, s, points[p, 0], points[p, 1],
                inv_res, ix0, iy0, k,
            )  # fmt: skip
            if col0 < 0 or row0 < 0 or col0 + width >= w or row0 + width >= h:
                continue  # the window is sized so this does not happen
            for a in range(width):
                r = row0 + a
                for b in range(width):
                    sc[j, a, b] += bilinear(field, r, col0 + b, fx, fy)
    top = -np.inf
    bj = 0
    ba = k
    bb = k
    for j in range(n_yaw):
        pen = yaw_penalty[n, j] if per_particle else 0.0
        for a in range(width):
            for b in range(width):
                val = sc[j, a, b] - prior[j, a, b] - pen
                sc[j, a, b] = val
                if val > top:
                    top = val
                    bj = j
                    ba = a
                    bb = b
    best_score[n] = top
    best_offset[n, 0] = bb - k
    best_offset[n, 1] = ba - k
    best_offset[n, 2] = bj
    refined[n, 0], refined[n, 1], refined[n, 2] = refine_peak(
        sc, bj, ba, bb, top, k, resolution, yaw_offsets, yaw_neighbours
    )


@njit(cache=True, nogil=True, inline="always")
def refine_peak(
    sc: np.ndarray,
    bj: int,
    ba: int,
    bb: int,
    top: float,
    k: int,
    resolution: float,
    yaw_offsets: np.ndarray,
    yaw_neighbours: np.ndarray,
) -> tuple[float, float, float]:
    """The peak ``top`` at (yaw ``bj``, row ``ba``, column ``bb``) of the score volume ``sc``
    (Y, 2k+1, 2k+1) as an offset below the grid: (dx m, dy m, dyaw rad), each part moved
    by the vertex of a parabola through its two neighbours along x, y and yaw."""
    width = 2 * k + 1
    dx = 0.0
    if 0 < bb < width - 1:
        dx = _vertex(sc[bj, ba, bb - 1], top, sc[bj, ba, bb + 1])
    dy = 0.0
    if 0 < ba < width - 1:
        dy = _vertex(sc[bj, ba - 1, bb], top, sc[bj, ba + 1, bb])
    lo = yaw_neighbours[bj, 0]
    hi = yaw_neighbours[bj, 1]
    dyaw = 0.0
    if lo >= 0 and hi >= 0:
        step = 0.5 * (yaw_offsets[hi] - yaw_offsets[lo])
        dyaw = _vertex(sc[lo, ba, bb], top, sc[hi, ba, bb]) * step
    return (bb - k + dx) * resolution, (ba - k + dy) * resolution, yaw_offsets[bj] + dyaw


@njit(cache=True, parallel=True, nogil=True)
def correlate_field(
    particles: np.ndarray,
    points: np.ndarray,
    support: np.ndarray,
    yaw_offsets: np.ndarray,
    yaw_neighbours: np.ndarray,
    k: int,
    resolution: float,
    field: np.ndarray,
    ix0: int,
    iy0: int,
    prior: np.ndarray,
    yaw_penalty: np.ndarray,
    scores: np.ndarray,
    best_score: np.ndarray,
    best_offset: np.ndarray,
    refined: np.ndarray,
) -> None:
    """Score every particle's ``(2k+1)^2`` whole-cell xy offsets at every yaw offset on
    the likelihood field, keep the best, and refine it below the grid by a parabola through
    its neighbours along x, y and yaw.

    particles: (N, 3) world poses (m, rad); points: (P, 2) vehicle frame (m); support: (P,)
    int32, points with 0 are left out (the same for every particle, see
    ``kernels.support_mask``). yaw_offsets: (Y,) rad, 0 first; yaw_neighbours: (Y, 2) int64
    index of the next smaller and larger yaw offset (-1: none). field: (H, W) float32 from
    ``field_window``, its cell (0, 0) is world cell ``(ix0, iy0)``; the field is sampled
    bilinearly between cell centres, so the score is continuous in the pose. prior:
    (Y, 2k+1, 2k+1) and yaw_penalty: (N, Y) or (0, Y) are subtracted as in
    ``kernels.correlate``. scores: (N, Y, 2k+1, 2k+1) float64 work space.

    Outputs: best_score (N,) float64; best_offset (N, 3) int64 [dx cells, dy cells, yaw
    index]; refined (N, 3) float64 [dx m, dy m, dyaw rad], the whole offset including the
    sub-cell refinement (each part within half a step of ``best_offset``).
    Ties go to the first offset in scan order, yaw offset 0 first.
    """
    for n in prange(particles.shape[0]):
        _correlate_one(
            n,
            particles,
            points,
            support,
            yaw_offsets,
            yaw_neighbours,
            k,
            resolution,
            field,
            ix0,
            iy0,
            prior,
            yaw_penalty,
            scores,
            best_score,
            best_offset,
            refined,
        )


@njit(cache=True, nogil=True)
def correlate_field_serial(
    particles: np.ndarray,
    points: np.ndarray,
    support: np.ndarray,
    yaw_offsets: np.ndarray,
    yaw_neighbours: np.ndarray,
    k: int,
    resolution: float,
    field: np.ndarray,
    ix0: int,
    iy0: int,
    prior: np.ndarray,
    yaw_penalty: np.ndarray,
    scores: np.ndarray,
    best_score: np.ndarray,
    best_offset: np.ndarray,
    refined: np.ndarray,
) -> None:
    """``correlate_field`` on the calling thread: the same outputs. For one pose (the back
    end's matches), where waking the parallel workers costs more than the scoring (on a
    loaded machine up to 10 ms a call, against about 1 ms of work)."""
    for n in range(particles.shape[0]):
        _correlate_one(
            n,
            particles,
            points,
            support,
            yaw_offsets,
            yaw_neighbours,
            k,
            resolution,
            field,
            ix0,
            iy0,
            prior,
            yaw_penalty,
            scores,
            best_score,
            best_offset,
            refined,
        )


@njit(cache=True, nogil=True, inline="always")
def _vertex(lo: float, mid: float, hi: float) -> float:
    """Offset in (-0.5, 0.5) of the vertex of the parabola through (-1, lo), (0, mid),
    (1, hi), ``mid`` the largest; 0 when the three are flat."""
    curv = lo - 2.0 * mid + hi
    if curv >= 0.0:
        return 0.0
    return min(0.5, max(-0.5, 0.5 * (lo - hi) / curv))


def yaw_neighbours(yaw_offsets: np.ndarray) -> np.ndarray:
    """(Y, 2) int64: for each yaw offset the index of the next smaller and the next
    larger one (-1 where there is none)."""
    order = np.argsort(yaw_offsets, kind="stable")
    out = np.full((yaw_offsets.shape[0], 2), -1, dtype=np.int64)
    for rank, j in enumerate(order):
        if rank > 0:
            out[j, 0] = order[rank - 1]
        if rank + 1 < len(order):
            out[j, 1] = order[rank + 1]
    return out
