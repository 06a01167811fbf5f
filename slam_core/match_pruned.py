"""The back end's coarse loop match with fewer lookups: the same answer as the exhaustive
search of ``likelihood.correlate_field_serial`` for one pose.

A loop candidate's coarse match scores every xy offset of a +-8 m window at every yaw
offset (28,577 poses at the defaults) with four bilinear lookups per point, and then asks
three things of the score volume: its best pose (refined by a parabola through its
neighbours), and whether the best score away from it (``second_best``), or away from it
across the street (``second_best_across``), exceeds ``keep`` (``max_second``) of it. Only
offsets scoring above ``keep`` x best can change any of those answers, so the window is cut
into blocks of ``BLOCK`` x ``BLOCK`` offsets per yaw, each bounded by the sum over the
points of the field's maximum over every cell the block's offsets can read (one lookup per
point in a max-dilated field, as in Cartographer's correlative matcher, Olson 2009); blocks
are scored exactly in order of their bound until the bound falls to ``keep`` of the best
so far. Offsets never scored are ``-inf`` in the returned volume, so the ambiguity tests
on it decide as on the whole volume (an unscored offset is at most ``keep`` of the best,
and so is anything it would have replaced); the best, its neighbours and every score that
is kept are the same floats as the exhaustive kernel's (the same expressions, each
offset's points summed in the same order).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from slam_core import likelihood

BLOCK = 3
# Relative and absolute slack on a bound before it may prune: a bilinear value can exceed
# the largest of its four cells by rounding, and the bound's sum rounds differently.
_REL = 1e-6
_ABS = 1e-9


@njit(cache=True, nogil=True)
def dilate(field: np.ndarray, block: int) -> np.ndarray:
    """(H, W) float32: at (r, c) the largest field value over rows r..r+block and columns
    c..c+block (cut at the edges): every cell a block of ``block`` offsets reads from a
    point placed at its first offset."""
    h, w = field.shape
    rows = np.empty((h, w), np.float32)
    for r in range(h):
        for c in range(w):
            m = field[r, c]
            for d in range(1, block + 1):
                if c + d < w and field[r, c + d] > m:
                    m = field[r, c + d]
            rows[r, c] = m
    out = np.empty((h, w), np.float32)
    for r in range(h):
        for c in range(w):
            m = rows[r, c]
            for d in range(1, block + 1):
                if r + d < h and rows[r + d, c] > m:
                    m = rows[r + d, c]
            out[r, c] = m
    return out


@njit(cache=True, nogil=True)
def _score_block(
    j: int,
    a0: int,
    a1: int,
    b0: int,
    b1: int,
    field: np.ndarray,
    row0: np.ndarray,
    col0: np.ndarray,
    fx: np.ndarray,
    fy: np.ndarray,
    ok: np.ndarray,
    sc: np.ndarray,
) -> None:
    """Exact scores of yaw ``j``'s offsets rows a0..a1-1, columns b0..b1-1, points in order
    (``_correlate_one``'s arithmetic: ``likelihood.place`` and ``likelihood.bilinear``)."""
    for a in range(a0, a1):
        for b in range(b0, b1):
            sc[j, a, b] = 0.0
    for p in range(row0.shape[1]):
        if not ok[j, p]:
            continue
        for a in range(a0, a1):
            r = row0[j, p] + a
            for b in range(b0, b1):
                sc[j, a, b] += likelihood.bilinear(field, r, col0[j, p] + b, fx[j, p], fy[j, p])


@njit(cache=True, nogil=True)
def correlate_pruned(
    guess: np.ndarray,
    points: np.ndarray,
    yaw_offsets: np.ndarray,
    yaw_neighbours: np.ndarray,
    k: int,
    resolution: float,
    field: np.ndarray,
    dilated: np.ndarray,
    ix0: int,
    iy0: int,
    keep: float,
    scores: np.ndarray,
    refined: np.ndarray,
) -> float:
    """``correlate_field_serial`` for one pose ``guess`` (3,), no prior, all points: the
    best score (returned), ``refined`` (3,) its offset [dx m, dy m, dyaw rad] and
    ``scores`` (Y, 2k+1, 2k+1) exact wherever it could exceed ``keep`` x best, ``-inf``
    elsewhere. ``dilated`` is ``dilate(field, BLOCK)``."""
    n_yaw = yaw_offsets.shape[0]
    n_pts = points.shape[0]
    width = 2 * k + 1
    inv_res = 1.0 / resolution
    h, w = field.shape
    row0 = np.empty((n_yaw, n_pts), np.int64)
    col0 = np.empty((n_yaw, n_pts), np.int64)
    fx = np.empty((n_yaw, n_pts))
    fy = np.empty((n_yaw, n_pts))
    ok = np.zeros((n_yaw, n_pts), np.bool_)
    for j in range(n_yaw):
        yaw = guess[2] + yaw_offsets[j]
        c = np.cos(yaw)
        s = np.sin(yaw)
        for p in range(n_pts):
            fx[j, p], fy[j, p], row0[j, p], col0[j, p] = likelihood.place(
                guess[0], guess[1], c, s, points[p, 0], points[p, 1], inv_res, ix0, iy0, k
            )
            ok[j, p] = not (
                col0[j, p] < 0
                or row0[j, p] < 0
                or col0[j, p] + width >= w
                or row0[j, p] + width >= h
            )
    nb = (width + BLOCK - 1) // BLOCK
    bounds = np.zeros(n_yaw * nb * nb)
    for j in range(n_yaw):
        for p in range(n_pts):
            if not ok[j, p]:
                continue
            for ba in range(nb):
                r = row0[j, p] + ba * BLOCK
                for bb in range(nb):
                    bounds[(j * nb + ba) * nb + bb] += dilated[r, col0[j, p] + bb * BLOCK]
    done = np.zeros((n_yaw, width, width), np.bool_)
    best = -np.inf
    for idx in np.argsort(-bounds, kind="mergesort"):
        if bounds[idx] * (1.0 + _REL) + _ABS <= keep * best:
            break  # every later block is bounded lower still
        j = idx // (nb * nb)
        ba = (idx // nb) % nb
        bb = idx % nb
        a0, b0 = ba * BLOCK, bb * BLOCK
        a1, b1 = min(a0 + BLOCK, width), min(b0 + BLOCK, width)
        _score_block(j, a0, a1, b0, b1, field, row0, col0, fx, fy, ok, scores)
        for a in range(a0, a1):
            for b in range(b0, b1):
                done[j, a, b] = True
                if scores[j, a, b] > best:
                    best = scores[j, a, b]
    top = -np.inf
    bj, ba, bb = 0, k, k
    for j in range(n_yaw):
        for a in range(width):
            for b in range(width):
                if not done[j, a, b]:
                    scores[j, a, b] = -np.inf
                elif scores[j, a, b] > top:
                    top = scores[j, a, b]
                    bj, ba, bb = j, a, b
    # the parabola's neighbours, scored where no block had them
    lo = yaw_neighbours[bj, 0]
    hi = yaw_neighbours[bj, 1]
    for j, a, b in ((bj, ba, bb - 1), (bj, ba, bb + 1), (bj, ba - 1, bb), (bj, ba + 1, bb)):
        if 0 <= a < width and 0 <= b < width and not done[j, a, b]:
            _score_block(j, a, a + 1, b, b + 1, field, row0, col0, fx, fy, ok, scores)
            done[j, a, b] = True
    for j in (lo, hi):
        if j >= 0 and not done[j, ba, bb]:
            _score_block(j, ba, ba + 1, bb, bb + 1, field, row0, col0, fx, fy, ok, scores)
            done[j, ba, bb] = True
    refined[0], refined[1], refined[2] = likelihood.refine_peak(
        scores, bj, ba, bb, top, k, resolution, yaw_offsets, yaw_neighbours
    )
    return top
