"""The lidar scale's compiled ICP and normals against the reference forms they replace:
scipy's KD-tree for the neighbours, numpy's eigen decomposition for the normals."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from slam_core import icp


def _cloud(seed: int, n: int = 500) -> np.ndarray:
    """Points on a few noisy wall segments and a scatter of clutter, tens of m across."""
    rng = np.random.default_rng(seed)
    walls = rng.uniform(-40.0, 40.0, size=(6, 2, 2))
    t = rng.uniform(0.0, 1.0, size=(n, 1))
    w = rng.integers(0, 6, n)
    pts = walls[w, 0] + t * (walls[w, 1] - walls[w, 0]) + rng.normal(0.0, 0.01, (n, 2))
    pts[: n // 10] = rng.uniform(-40.0, 40.0, size=(n // 10, 2))  # clutter
    return pts


def test_nearest_is_the_kd_trees_within_every_reach() -> None:
    for seed in range(3):
        dst = _cloud(seed)
        queries = _cloud(seed + 10) * 0.5 + np.random.default_rng(seed).normal(0, 0.3, (500, 2))
        grid = icp.buckets(dst, icp.CELL)
        tree = cKDTree(dst)
        for reach in (0.3, 0.5, 1.0, 2.0):
            d, j = tree.query(queries, distance_upper_bound=reach)
            got = np.array([icp._nearest(x, y, dst, grid, icp.CELL, reach) for x, y in queries])
            want = np.where(np.isfinite(d), j, -1)
            assert np.array_equal(got, want)
            assert 0 < (got >= 0).sum() < got.size  # some within reach, some not


def test_neighbour_searches_break_ties_by_the_lower_index() -> None:
    """On a cloud with repeated and grid-aligned points (many equal distances) the
    pruned searches give what a brute-force one does: nearest, then the lower index."""
    rng = np.random.default_rng(7)
    pts = np.round(rng.uniform(-6.0, 6.0, size=(400, 2)) * 4.0) / 4.0
    pts[:150] = pts[150:300]
    grid = icp.buckets(pts, icp.CELL)
    queries = np.round(rng.uniform(-7.0, 7.0, size=(400, 2)) * 8.0) / 8.0
    for reach in (0.3, 0.5, 1.0, 2.0):
        for x, y in queries:
            d2 = (pts[:, 0] - x) ** 2 + (pts[:, 1] - y) ** 2
            inside = np.flatnonzero(d2 < reach * reach)
            want = inside[np.lexsort((inside, d2[inside]))][0] if inside.size else -1
            assert icp._nearest(x, y, pts, grid, icp.CELL, reach) == want
    near_grid = icp.buckets(pts, icp.NEAR)
    near, near_d2 = np.empty(8, np.int64), np.empty(8)
    for p in range(pts.shape[0]):
        d2 = ((pts - pts[p]) ** 2).sum(axis=1)
        inside = np.flatnonzero(d2 < 1.0)
        want = inside[np.lexsort((inside, d2[inside]))][:8]
        found = icp._k_nearest(p, pts, near_grid, icp.NEAR, 1.0, near, near_d2)
        assert found == want.size and np.array_equal(near[:found], want)


def test_line_normals_are_the_eigen_decompositions() -> None:
    k, reach, flat = 8, 2.0, 0.1
    for seed in range(3):
        pts = _cloud(seed)
        normals, ok = icp.line_normals(pts, k, reach, flat)
        d, idx = cKDTree(pts).query(pts, k=k)
        nb = pts[idx] - pts[idx].mean(axis=1, keepdims=True)
        w, v = np.linalg.eigh(np.einsum("pki,pkj->pij", nb, nb) / k)
        want_ok = (w[:, 0] / np.maximum(w[:, 1], 1e-12) < flat) & (d[:, -1] < reach)
        assert np.array_equal(ok, want_ok)
        assert 0 < ok.sum() < ok.size
        # the same line (up to the sign, which a registration does not see)
        dot = np.abs(np.einsum("pi,pi->p", normals[ok], v[ok, :, 0]))
        np.testing.assert_allclose(dot, 1.0, atol=1e-9)


def test_icp_recovers_a_known_displacement_and_stops_where_nothing_faces_along() -> None:
    dst = _cloud(4, 600)
    normals, ok = icp.line_normals(dst, 8, 2.0, 0.1)
    true = np.array([0.4, -0.2, 0.01])  # src's frame in dst's
    c, s = np.cos(true[2]), np.sin(true[2])
    src = (dst - true[:2]) @ np.array([[c, -s], [s, c]])  # the same points seen from ``true``
    src_normals, src_ok = icp.line_normals(src, 8, 2.0, 0.1)
    reaches = np.array([1.0, 0.5, 0.3])
    args = (reaches, 3, 30, 1e-4, 0.05, 30)
    lines = np.flatnonzero(src_ok)
    status, x, h = icp.icp(
        src, src_normals, lines, dst, np.zeros(3), *args, np.zeros(0), 3.0, False
    )
    assert status == icp.DONE
    np.testing.assert_allclose(x, true, atol=1e-6)
    # screening: the first iteration at the guess, and its information tested along a direction
    status, x0, h0 = icp.icp(
        src, src_normals, lines, dst, np.zeros(3), *args, np.zeros(0), 3.0, True
    )
    assert status == icp.DONE and np.array_equal(x0, np.zeros(3)) and h0[0, 0] > 0
    along = np.array([1.0, 0.0])
    status, *_ = icp.icp(src, src_normals, lines, dst, np.zeros(3), *args, along, 1e12, True)
    assert status == icp.UNINFORMATIVE
    status, *_ = icp.icp(
        src, src_normals, lines, dst + 100.0, np.zeros(3), *args, along, 3.0, False
    )
    assert status == icp.TOO_FEW
    assert ok.sum() > 100
