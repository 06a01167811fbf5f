"""Compiled point-to-line ICP and line normals of the lidar scale (numba).

``slam_core.lidar_scale`` registers some 1,500 pairs of keyframe clouds (<= 600 points)
per drive. In numpy each Gauss-Newton iteration was ~15 array calls and a KD-tree query,
and each cloud's normals a KD-tree query and a stack of 2 x 2 eigen decompositions, so the
calls, not the arithmetic, set the cost. Here a registration is one compiled loop and a
cloud's normals another: neighbours from a bucket grid (``Buckets``: a point within ``r``
m is in the cells within ``ceil(r / cell)`` of the query's, searched from the query's
column outward, a column or row farther than the best so far skipped), the weighted
normal equations summed point by point, a 3 x 3 solve; the normals' 2 x 2 eigen problem
in closed form. Neighbour searches are exact (ties: the lower index); the sums run in point
order, so results are deterministic, though not the numpy form's bits (BLAS and LAPACK
sum in their own orders): the matrix decided on that (bench/RESULTS.md, session 9).

Points (P, 2) m in each cloud's own frame; poses (3,) [x, y, yaw] m and rad.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# what ``icp`` found: a pose and its information, or why not
DONE, TOO_FEW, UNINFORMATIVE = 0, 1, 2
# bucket size (m): about the smallest correspondence distance of the lidar scale's ICP
# (0.3 m), so a search at that reach looks at 3 x 3 small cells
CELL = 0.25
# the normals' first search radius (m): a point's 8 nearest are usually well within it
NEAR = 0.5
# m taken off a column's distance before it is skipped: a point's bucket comes from a
# rounded division, so it may lie a few ulps outside the column's exact bounds
_SLACK = 1e-6


@njit(cache=True, nogil=True)
def buckets(points: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``points`` (Q, 2) in square buckets of ``cell`` m: (Q,) their indices sorted by
    bucket (stable), (Q,) the sorted buckets (``ix * ny + iy``: a column's buckets are
    contiguous, found by bisection; a dense table would be most of the work for a cloud
    100 m across) and [x0, y0, nx, ny] (the grid's corner, m, and size, cells)."""
    q = points.shape[0]
    x0 = points[:, 0].min()
    y0 = points[:, 1].min()
    nx = int((points[:, 0].max() - x0) / cell) + 1
    ny = int((points[:, 1].max() - y0) / cell) + 1
    bucket = np.empty(q, dtype=np.int64)
    for i in range(q):
        bucket[i] = int((points[i, 0] - x0) / cell) * ny + int((points[i, 1] - y0) / cell)
    order = np.argsort(bucket, kind="mergesort")
    return order, bucket[order], np.array([x0, y0, float(nx), float(ny)])


@njit(cache=True, nogil=True, inline="always")
def _column(keys: np.ndarray, ix: int, ny: int, cy: int, span: int) -> tuple[int, int]:
    """The run of sorted ``keys`` in column ``ix`` from row ``cy - span`` to ``cy + span``."""
    lo = ix * ny + max(cy - span, 0)
    hi = ix * ny + min(cy + span, ny - 1)
    first = int(np.searchsorted(keys, lo, side="left"))
    return first, int(np.searchsorted(keys, hi, side="right"))


@njit(cache=True, nogil=True, inline="always")
def _beyond(ix: int, cx: int, px: float, x0: float, cell: float, bound: float) -> bool:
    """Whether every point of bucket column ``ix`` (the grid's corner at x ``x0``) is
    farther than ``sqrt(bound)`` m from a query at x ``px`` in column ``cx``."""
    if ix == cx:
        return False
    edge = x0 + (ix if ix > cx else ix + 1) * cell
    gap = abs(px - edge) - _SLACK
    return gap > 0.0 and gap * gap > bound


@njit(cache=True, nogil=True, inline="always")
def _rows(bound: float, cell: float, span: int) -> int:
    """How many rows either side of a query's can hold a point within ``sqrt(bound)`` m:
    a row ``m`` away is at least ``m - 1`` cells off (at most ``span``)."""
    return min(span, int((math.sqrt(bound) + _SLACK) / cell) + 1)


@njit(cache=True, nogil=True)
def _nearest(
    px: float,
    py: float,
    points: np.ndarray,
    grid: tuple[np.ndarray, np.ndarray, np.ndarray],
    cell: float,
    reach: float,
) -> int:
    """The index of the point of ``points`` (``grid``: its ``buckets``) nearest (px, py)
    and nearer than ``reach`` m, or -1."""
    order, keys, shape = grid
    nx = int(shape[2])
    ny = int(shape[3])
    span = int(math.ceil(reach / cell))
    fx = math.floor((px - shape[0]) / cell)
    fy = math.floor((py - shape[1]) / cell)
    if fx < -span or fy < -span or fx >= nx + span or fy >= ny + span:
        return -1
    cx = int(fx)
    cy = int(fy)
    lo = max(cx - span, 0)
    hi = min(cx + span + 1, nx)
    best = -1
    best_d2 = reach * reach
    # the query's column, then outward on each side while a column's near edge is within
    # the best distance so far: one beyond it holds no nearer point, nor one as near (so
    # the answer, ties included, is the full search's)
    start = min(max(cx, lo), hi - 1)
    for side in range(2):
        ix = start if side == 0 else start - 1
        while lo <= ix < hi:
            if _beyond(ix, cx, px, shape[0], cell, best_d2):
                break
            first, end = _column(keys, ix, ny, cy, _rows(best_d2, cell, span))
            for t in range(first, end):
                j = order[t]
                dx = px - points[j, 0]
                dy = py - points[j, 1]
                d2 = dx * dx + dy * dy
                if d2 < best_d2 or (d2 == best_d2 and best >= 0 and j < best):
                    best = j
                    best_d2 = d2
            ix = ix + 1 if side == 0 else ix - 1
    return best


@njit(cache=True, nogil=True)
def _k_nearest(
    p: int,
    points: np.ndarray,
    grid: tuple[np.ndarray, np.ndarray, np.ndarray],
    cell: float,
    reach: float,
    near: np.ndarray,
    near_d2: np.ndarray,
) -> int:
    """The ``near.shape[0]`` points nearest point ``p`` of ``points`` (itself included)
    and nearer than ``reach`` m into ``near``, nearest first (ties: the lower index), their
    squared distances into ``near_d2``; returns how many there are."""
    order, keys, shape = grid
    k = near.shape[0]
    nx = int(shape[2])
    ny = int(shape[3])
    span = int(math.ceil(reach / cell))
    px = points[p, 0]
    py = points[p, 1]
    cx = int((px - shape[0]) / cell)
    cy = int((py - shape[1]) / cell)
    reach2 = reach * reach
    found = 0
    lo = max(cx - span, 0)
    hi = min(cx + span + 1, nx)
    # as in ``_nearest``: outward from the query's column, a column or row farther than
    # the k-th nearest so far (once there are k) skipped; the k kept do not depend on the
    # order points are met in
    start = min(max(cx, lo), hi - 1)
    for side in range(2):
        ix = start if side == 0 else start - 1
        while lo <= ix < hi:
            bound = near_d2[k - 1] if found == k else reach2
            if _beyond(ix, cx, px, shape[0], cell, bound):
                break
            first, end = _column(keys, ix, ny, cy, _rows(bound, cell, span))
            for t in range(first, end):
                j = order[t]
                dx = points[j, 0] - px
                dy = points[j, 1] - py
                d2 = dx * dx + dy * dy
                if d2 >= reach2:
                    continue
                last = near_d2[k - 1]
                if found == k and (d2 > last or (d2 == last and j > near[k - 1])):
                    continue
                at = min(found, k - 1)  # insert, keeping (d2, index) ascending
                while at > 0 and (
                    near_d2[at - 1] > d2 or (near_d2[at - 1] == d2 and near[at - 1] > j)
                ):
                    near_d2[at] = near_d2[at - 1]
                    near[at] = near[at - 1]
                    at -= 1
                near_d2[at] = d2
                near[at] = j
                found = min(found + 1, k)
            ix = ix + 1 if side == 0 else ix - 1
    return found


@njit(cache=True, nogil=True)
def _line_fit(points: np.ndarray, near: np.ndarray) -> tuple[float, float, float]:
    """Of the neighbourhood ``near`` (k,) of ``points``: its covariance's smaller / larger
    eigenvalue and the unit normal (the smaller's eigenvector), in closed form."""
    k = near.shape[0]
    mx = 0.0
    my = 0.0
    for q in range(k):
        mx += points[near[q], 0]
        my += points[near[q], 1]
    mx /= k
    my /= k
    a = 0.0
    b = 0.0
    c = 0.0
    for q in range(k):
        dx = points[near[q], 0] - mx
        dy = points[near[q], 1] - my
        a += dx * dx
        b += dx * dy
        c += dy * dy
    a /= k
    b /= k
    c /= k
    # the larger eigenvalue's direction is at angle theta; the normal is across it
    theta = 0.5 * math.atan2(2.0 * b, a - c)
    larger = 0.5 * (a + c) + math.hypot(0.5 * (a - c), b)
    smaller = (a * c - b * b) / larger if larger > 0.0 else 0.0
    return smaller / max(larger, 1e-12), -math.sin(theta), math.cos(theta)


@njit(cache=True, nogil=True)
def line_normals(
    points: np.ndarray, k: int, reach: float, max_flatness: float
) -> tuple[np.ndarray, np.ndarray]:
    """(P, 2) unit normals of ``points`` (P, 2) from each one's ``k`` nearest (itself
    included) and (P,) whether its neighbourhood is a line: the ``k``-th nearer than
    ``reach`` m and the covariance's smaller / larger eigenvalue below ``max_flatness``
    (a point that is no line keeps the normal (0, 1))."""
    n = points.shape[0]
    cell = NEAR
    grid = buckets(points, cell)
    normals = np.zeros((n, 2))
    normals[:, 1] = 1.0
    ok = np.zeros(n, dtype=np.bool_)
    near = np.empty(k, dtype=np.int64)
    near_d2 = np.empty(k)
    first = min(NEAR, reach)
    for p in range(n):
        # all k within ``first``: they are the k nearest; else search the whole reach
        found = _k_nearest(p, points, grid, cell, first, near, near_d2)
        if found < k and first < reach:
            found = _k_nearest(p, points, grid, cell, reach, near, near_d2)
        if found < k:
            continue
        flatness, nx, ny = _line_fit(points, near)
        normals[p, 0] = nx
        normals[p, 1] = ny
        ok[p] = flatness < max_flatness
    return normals, ok


@njit(cache=True, nogil=True)
def along_information(h: np.ndarray, along: np.ndarray) -> float:
    """Information (3, 3) ``h`` on the translation along the unit direction ``along`` (2,),
    the heading and the other direction marginalised out."""
    cov = np.linalg.inv(h + 1e-9 * np.eye(3))
    return 1.0 / (
        along[0] * (cov[0, 0] * along[0] + cov[0, 1] * along[1])
        + along[1] * (cov[1, 0] * along[0] + cov[1, 1] * along[1])
    )


# Over 80 lines on purpose: one compiled loop nest per registration.
@njit(cache=True, nogil=True)
def icp(
    src: np.ndarray,
    normals: np.ndarray,
    lines: np.ndarray,
    dst: np.ndarray,
    guess: np.ndarray,
    reaches: np.ndarray,
    reach_iterations: int,
    iterations: int,
    tolerance: float,
    cauchy: float,
    min_matches: int,
    along: np.ndarray,
    min_information: float,
    screen: bool,
) -> tuple[int, np.ndarray, np.ndarray]:
    """Point-to-line ICP of ``src`` (P, 2) onto ``dst`` (Q, 2) from ``guess`` (3,): the
    source's points ``lines`` (L,) with their unit ``normals`` (P, 2), each matched to its
    nearest target point within ``reaches[it // reach_iterations]`` m (the last reach for
    the rest), Cauchy weights of scale ``cauchy`` m, Gauss-Newton steps until one is below
    ``tolerance`` once the last reach is in use; ``screen``: the first iteration only.
    Returns (``DONE``, or ``TOO_FEW`` (fewer than ``min_matches`` matches), or
    ``UNINFORMATIVE`` (the first iteration's information along the unit ``along`` (2,)
    below ``min_information``; ``along`` of shape (0,): no test), the pose (3,), its
    information (3, 3))."""
    grid = buckets(dst, CELL)
    x = guess.astype(np.float64).copy()
    h = np.zeros((3, 3))
    g = np.zeros(3)
    damping = 1e-9 * np.eye(3)
    last_reach = reach_iterations * reaches.shape[0] - 1
    for it in range(iterations):
        reach = reaches[min(it // reach_iterations, reaches.shape[0] - 1)]
        c = math.cos(x[2])
        s = math.sin(x[2])
        h[:, :] = 0.0
        g[:] = 0.0
        hits = 0
        for t in range(lines.shape[0]):
            p = lines[t]
            qx = src[p, 0]
            qy = src[p, 1]
            mx = qx * c - qy * s + x[0]
            my = qx * s + qy * c + x[1]
            j = _nearest(mx, my, dst, grid, CELL, reach)
            if j < 0:
                continue
            hits += 1
            nx = normals[p, 0] * c - normals[p, 1] * s
            ny = normals[p, 0] * s + normals[p, 1] * c
            r = (mx - dst[j, 0]) * nx + (my - dst[j, 1]) * ny
            jac = (nx, ny, nx * (-s * qx - c * qy) + ny * (c * qx - s * qy))
            w = 1.0 / (1.0 + (r / cauchy) ** 2)
            for a in range(3):
                g[a] += w * jac[a] * r
                for b in range(3):
                    h[a, b] += w * jac[a] * jac[b]
        if hits < min_matches:
            return TOO_FEW, x, h
        if it == 0 and along.shape[0] == 2 and along_information(h, along) < min_information:
            return UNINFORMATIVE, x, h
        if screen:
            return DONE, x, h
        step = -np.linalg.solve(h + damping, g)
        x += step
        if it >= last_reach and np.abs(step).max() < tolerance:
            break
    return DONE, x, h
