"""Offline pose-graph back end: loop closure by correlative scan matching, then SE(2)
Gauss-Newton / Levenberg-Marquardt with a robust kernel on the loop edges.

The particle filter front end keeps one map built from its mean estimate, so the drift it
accumulates while exploring stays in the map and in the trajectory. This module takes the
front end's poses at the scan stamps and the scans' points and

1. makes every scan a node (``keyframes`` can thin them; poses between keyframes are
   carried rigidly with the correction of the keyframe before them);
2. adds sequential edges between consecutive nodes: the front end's relative pose,
   refined by matching the scan against a small map of the few nodes before it
   (``BackendParams.seq_*``);
3. looks for loop closures: for node ``i`` the nodes ``j`` far back in the graph (index
   and travelled distance) whose current pose is within ``loop_radius``; scan ``i`` is
   matched against a fresh map of the scans of nodes ``j - loop_window .. j +
   loop_window`` at their current poses, coarse (``coarse_resolution``, wide search) then
   fine. Only strong (``min_score`` fraction of the points) and unambiguous (second best
   peak, outside ``exclusion`` of the best, below ``max_second`` of it) matches become
   edges, and those carry a Dynamic Covariance Scaling kernel (a closed form of switchable
   constraints), so a false match that passes the tests is switched off by the optimiser;
4. optimises with the first node fixed, and repeats detection and optimisation a few
   rounds (after an optimisation more candidates come within range).

Poses are (N, 3) [x, y, yaw] world, m and rad; scan points (P, 2) in the vehicle frame, m.
Deterministic: no randomness, and the compiled kernels used give the same results whatever
the thread schedule.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from slam_core import kernels, likelihood
from slam_core.grid import TiledGrid


@dataclass(frozen=True)
class BackendParams:
    """Settings of the back end (lengths in m, angles in rad unless named ``_deg``)."""

    # --- sequential edges ------------------------------------------------------------
    seq_sigma_xy: float = 0.05  # std of a sequential edge's translation (m)
    seq_sigma_yaw_deg: float = 0.5  # std of its rotation
    seq_refine: bool = True  # refine the front end's step by matching to the last nodes
    seq_window: int = 1  # nodes before i in that small map
    seq_search: float = 0.3  # +- m of that search
    seq_search_yaw_deg: float = 3.0
    seq_yaw_step_deg: float = 0.5
    seq_min_score: float = 0.3  # weaker step matches fall back on the front end's step
    match_temperature: float = 1.0  # score units (points) of the match covariance
    odo_sigma_xy: float = 0.01  # odometry edges (when odometry is given): std floor (m)
    odo_frac: float = 0.03  # plus this fraction of the step length
    odo_sigma_yaw_deg: float = 2.0
    odo_yaw_frac: float = 0.05  # plus this fraction of the turn
    # --- loop closure ----------------------------------------------------------------
    min_gap: int = 20  # nodes between i and a candidate j
    min_travel: float = 5.0  # travelled distance between j and i (m)
    loop_radius: float = 4.0  # candidates within this distance at the current poses (m)
    loop_window: int = 10  # local map of nodes j - w .. j + w
    max_candidates: int = 2  # per node per round, nearest first, > 2 w nodes apart
    coarse_resolution: float = 0.1
    coarse_sigma: float = 0.15
    coarse_search: float = 2.0  # +- m
    coarse_search_yaw_deg: float = 8.0
    coarse_yaw_step_deg: float = 1.0
    fine_resolution: float = 0.05
    fine_sigma: float = 0.1
    fine_search: float = 0.2
    fine_search_yaw_deg: float = 1.5
    fine_yaw_step_deg: float = 0.25
    min_score: float = 0.5  # fine score / number of points
    max_second: float = 0.8  # second best peak / best (coarse)
    exclusion: float = 0.4  # m: the second best is sought outside this of the best
    exclusion_yaw_deg: float = 4.0
    min_points: int = 40
    loop_sigma_xy: float = 0.05
    loop_sigma_yaw_deg: float = 0.5
    dcs_phi: float = 5.0  # DCS kernel: edges with chi2 >> phi are switched off
    dcs_anneal: tuple[float, ...] = (1e4, 1e3, 1e2)  # phi of the first solves (GNC)
    # --- optimisation ----------------------------------------------------------------
    rounds: int = 4
    iterations: int = 30
    tolerance: float = 1e-6  # stop when the largest update is below this (m / rad)
    # --- maps ------------------------------------------------------------------------
    log_odds_hit: float = float(np.log(4.0))
    log_odds_free: float = float(np.log(4.0))
    log_odds_clamp: float = 100.0


@dataclass
class Edges:
    """Pose-graph edges: ``z[e]`` is node ``j[e]``'s pose in node ``i[e]``'s frame,
    ``info[e]`` (3, 3) its information (in ``i``'s frame), ``robust[e]`` True for an edge
    with the DCS kernel."""

    i: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    j: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    z: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    info: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    robust: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))

    def __len__(self) -> int:
        return int(self.i.shape[0])

    def add(self, i: int, j: int, z: np.ndarray, info: np.ndarray, robust: bool) -> None:
        self.i = np.append(self.i, np.int64(i))
        self.j = np.append(self.j, np.int64(j))
        self.z = np.vstack([self.z, np.asarray(z, dtype=np.float64).reshape(1, 3)])
        self.info = np.concatenate([self.info, np.asarray(info, dtype=np.float64)[None]])
        self.robust = np.append(self.robust, bool(robust))


@dataclass(frozen=True)
class Match:
    """A scan match: ``pose`` the matched world pose, ``score`` the fine score as a
    fraction of the points, ``second`` the best coarse score outside the exclusion zone
    over the best coarse score (1 = ambiguous), ``n_points`` the points used."""

    pose: np.ndarray
    score: float
    second: float
    n_points: int


# --- SE(2) ------------------------------------------------------------------------------
def wrap(a: np.ndarray | float) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi


def between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pose ``b`` in the frame of pose ``a``: (..., 3), yaw wrapped."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    d = b - a
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack(
        [c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], wrap(d[..., 2])], -1
    )


def oplus(a: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Pose ``a`` composed with the relative pose ``z`` (..., 3)."""
    a = np.asarray(a, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack(
        [
            a[..., 0] + c * z[..., 0] - s * z[..., 1],
            a[..., 1] + s * z[..., 0] + c * z[..., 1],
            a[..., 2] + z[..., 2],
        ],
        -1,
    )


def information(sigma_xy: float, sigma_yaw: float) -> np.ndarray:
    """(3, 3) diagonal information of independent x, y (m) and yaw (rad) errors."""
    return np.diag([1.0 / sigma_xy**2, 1.0 / sigma_xy**2, 1.0 / sigma_yaw**2])


# --- optimisation -----------------------------------------------------------------------
def edge_errors(poses: np.ndarray, edges: Edges) -> np.ndarray:
    """(E, 3) residuals ``between(x_i, x_j) - z`` (yaw wrapped)."""
    r = between(poses[edges.i], poses[edges.j]) - edges.z
    r[:, 2] = wrap(r[:, 2])
    return r


def edge_weights(poses: np.ndarray, edges: Edges, phi: float) -> np.ndarray:
    """(E,) kernel weights: 1 for plain edges; DCS ``s^2``, ``s = min(1, 2 phi / (phi +
    chi2))``, for robust ones (Agarwal et al. 2013)."""
    r = edge_errors(poses, edges)
    chi2 = np.einsum("ea,eab,eb->e", r, edges.info, r)
    s = np.minimum(1.0, 2.0 * phi / (phi + chi2))
    return np.where(edges.robust, s * s, 1.0)


def total_cost(poses: np.ndarray, edges: Edges, phi: float) -> float:
    """Sum of the weighted chi2 of the edges (DCS-weighted for robust ones)."""
    r = edge_errors(poses, edges)
    chi2 = np.einsum("ea,eab,eb->e", r, edges.info, r)
    return float((edge_weights(poses, edges, phi) * chi2).sum())


def _normal_equations(
    poses: np.ndarray, edges: Edges, weights: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Dense ``H`` (3N, 3N) and ``b`` (3N,) of the weighted linearised edges."""
    n = poses.shape[0]
    xi, xj = poses[edges.i], poses[edges.j]
    r = edge_errors(poses, edges)
    c, s = np.cos(xi[:, 2]), np.sin(xi[:, 2])
    dx, dy = xj[:, 0] - xi[:, 0], xj[:, 1] - xi[:, 1]
    e = len(edges)
    a = np.zeros((e, 3, 3))
    b = np.zeros((e, 3, 3))
    # d between / d x_i
    a[:, 0, 0], a[:, 0, 1], a[:, 0, 2] = -c, -s, -s * dx + c * dy
    a[:, 1, 0], a[:, 1, 1], a[:, 1, 2] = s, -c, -c * dx - s * dy
    a[:, 2, 2] = -1.0
    # d between / d x_j
    b[:, 0, 0], b[:, 0, 1] = c, s
    b[:, 1, 0], b[:, 1, 1] = -s, c
    b[:, 2, 2] = 1.0
    om = edges.info * weights[:, None, None]
    at_om = np.einsum("eba,ebc->eac", a, om)
    bt_om = np.einsum("eba,ebc->eac", b, om)
    h4 = np.zeros((n, n, 3, 3))
    np.add.at(h4, (edges.i, edges.i), at_om @ a)
    np.add.at(h4, (edges.i, edges.j), at_om @ b)
    np.add.at(h4, (edges.j, edges.i), bt_om @ a)
    np.add.at(h4, (edges.j, edges.j), bt_om @ b)
    g = np.zeros((n, 3))
    np.add.at(g, edges.i, np.einsum("eab,eb->ea", at_om, r))
    np.add.at(g, edges.j, np.einsum("eab,eb->ea", bt_om, r))
    return h4.transpose(0, 2, 1, 3).reshape(3 * n, 3 * n), g.reshape(-1)


def optimise(
    poses: np.ndarray,
    edges: Edges,
    phi: float = 5.0,
    iterations: int = 30,
    tolerance: float = 1e-6,
    fixed: int = 0,
) -> np.ndarray:
    """Levenberg-Marquardt on SE(2) with node ``fixed`` held; (N, 3) optimised poses.

    The DCS weights of the robust edges are recomputed at every iteration (iteratively
    reweighted least squares); a step is kept only if it lowers the weighted cost.
    """
    x = np.array(poses, dtype=np.float64)
    n = x.shape[0]
    if len(edges) == 0 or n < 2:
        return x
    free = np.ones(3 * n, dtype=bool)
    free[3 * fixed : 3 * fixed + 3] = False
    lam = 1e-4
    cost = total_cost(x, edges, phi)
    for _ in range(iterations):
        w = edge_weights(x, edges, phi)
        h, g = _normal_equations(x, edges, w)
        hf = h[np.ix_(free, free)]
        gf = g[free]
        improved = False
        for _ in range(10):
            damped = hf + lam * np.diag(np.diag(hf) + 1e-9)
            step = np.zeros(3 * n)
            step[free] = -np.linalg.solve(damped, gf)
            cand = x + step.reshape(n, 3)
            new_cost = total_cost(cand, edges, phi)
            if new_cost <= cost:
                x, cost = cand, new_cost
                lam = max(lam / 10.0, 1e-9)
                improved = True
                break
            lam *= 10.0
        if not improved or np.abs(step).max() < tolerance:
            break
    return x


# --- scans and maps ---------------------------------------------------------------------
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
    them (``kernels.scan_points_2d``). ranges: (S, B); directions: (B, 3); translation:
    (3,) lidar origin in the vehicle frame."""
    buf = np.zeros((ranges.shape[1], 2))
    out = []
    tr = np.asarray(translation, dtype=np.float64)
    for row in ranges:
        n = kernels.scan_points_2d(row, directions, tr, min_range, max_range, z_min, z_max, buf)
        out.append(buf[:n].copy())
    return out


def build_grid(
    poses: np.ndarray,
    points: Sequence[np.ndarray],
    sensor_xy: np.ndarray,
    resolution: float,
    nodes: Sequence[int] | np.ndarray | None = None,
    params: BackendParams | None = None,
    tile_size: int = 64,
) -> TiledGrid:
    """A fresh occupancy grid with the scans of ``nodes`` (default all) ray traced at
    ``poses`` (``kernels.update_map``); use it to rebuild the map from corrected poses."""
    p = params or BackendParams()
    grid = TiledGrid(resolution, tile_size)
    sxy = np.ascontiguousarray(np.asarray(sensor_xy, dtype=np.float64)[:2])
    idx = range(len(points)) if nodes is None else nodes
    for k in idx:
        pts = points[k]
        if pts.shape[0] == 0:
            continue
        pose = np.ascontiguousarray(poses[k], dtype=np.float64)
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
            p.log_odds_hit,
            p.log_odds_free,
            p.log_odds_clamp,
        )
    return grid


def _grid_bounds(grid: TiledGrid, pad: int) -> tuple[int, int, int, int]:
    rows, cols = np.nonzero(grid.table >= 0)
    ts = grid.tile_size
    ix0 = int((grid.tx0 + cols.min()) * ts) - pad
    iy0 = int((grid.ty0 + rows.min()) * ts) - pad
    ix1 = int((grid.tx0 + cols.max() + 1) * ts) + pad
    iy1 = int((grid.ty0 + rows.max() + 1) * ts) + pad
    return ix0, iy0, ix1, iy1


def _yaw_table(half_deg: float, step_deg: float) -> np.ndarray:
    """Yaw offsets (rad), 0 first, then +-step, +-2 step ... up to +-half."""
    m = int(round(half_deg / step_deg))
    vals = [0.0]
    for q in range(1, m + 1):
        vals += [q * step_deg, -q * step_deg]
    return np.deg2rad(np.array(vals))


def correlate(
    grid: TiledGrid,
    sigma: float,
    guess: np.ndarray,
    points: np.ndarray,
    search: float,
    search_yaw_deg: float,
    yaw_step_deg: float,
) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    """Correlative match of ``points`` from ``guess`` on the likelihood field of ``grid``
    over +-``search`` m (whole cells) and +-``search_yaw_deg`` (``likelihood.
    correlate_field`` with one particle, no prior). Returns the refined pose, its score
    (sum of field values over all points), the (Y, W, W) score volume and the yaw
    offsets."""
    res = grid.resolution
    k = max(1, int(np.ceil(search / res)))
    yaw = _yaw_table(search_yaw_deg, yaw_step_deg)
    width = 2 * k + 1
    window = likelihood.field_window(
        (grid.shift, grid.table, grid.ty0, grid.tx0, grid.pool),
        _grid_bounds(grid, k + 3),
        res,
        sigma,
    )
    particle = np.asarray(guess, dtype=np.float64).reshape(1, 3).copy()
    scores = np.zeros((1, yaw.shape[0], width, width))
    best_score = np.zeros(1)
    best_offset = np.zeros((1, 3), dtype=np.int64)
    refined = np.zeros((1, 3))
    likelihood.correlate_field(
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


def second_best(
    volume: np.ndarray, yaw: np.ndarray, resolution: float, excl: float, excl_yaw: float
) -> float:
    """Best score of ``volume`` (Y, W, W) farther than ``excl`` m (in x or y) or
    ``excl_yaw`` rad from its maximum."""
    j, a, b = np.unravel_index(int(np.argmax(volume)), volume.shape)
    width = volume.shape[1]
    ex = int(np.ceil(excl / resolution))
    rows = np.abs(np.arange(width) - a) <= ex
    cols = np.abs(np.arange(width) - b) <= ex
    near_yaw = np.abs(yaw - yaw[j]) <= excl_yaw
    keep = np.ones(volume.shape, dtype=bool)
    keep[np.ix_(near_yaw, rows, cols)] = False
    return float(volume[keep].max()) if keep.any() else -np.inf


def match_scan(
    coarse: TiledGrid,
    fine: TiledGrid,
    guess: np.ndarray,
    points: np.ndarray,
    params: BackendParams,
) -> Match:
    """Coarse wide correlative search on ``coarse`` then a fine one on ``fine`` around
    its best; see ``Match``."""
    p = params
    n = points.shape[0]
    pose_c, best_c, vol, yaw = correlate(
        coarse,
        p.coarse_sigma,
        guess,
        points,
        p.coarse_search,
        p.coarse_search_yaw_deg,
        p.coarse_yaw_step_deg,
    )
    second = second_best(vol, yaw, coarse.resolution, p.exclusion, np.deg2rad(p.exclusion_yaw_deg))
    pose_f, best_f, _, _ = correlate(
        fine,
        p.fine_sigma,
        pose_c,
        points,
        p.fine_search,
        p.fine_search_yaw_deg,
        p.fine_yaw_step_deg,
    )
    ratio = second / best_c if best_c > 0 else 1.0
    return Match(pose_f, best_f / max(n, 1), float(ratio), n)


# --- graph construction -----------------------------------------------------------------
def travelled(poses: np.ndarray) -> np.ndarray:
    """(N,) path length from the first pose (m)."""
    step = np.hypot(*np.diff(poses[:, :2], axis=0).T)
    return np.concatenate([[0.0], np.cumsum(step)])


def match_covariance(
    volume: np.ndarray, yaw: np.ndarray, resolution: float, temperature: float
) -> np.ndarray:
    """(3, 3) covariance of a match's offset [dx, dy, dyaw] (world frame): the moments of
    ``exp((score - best) / temperature)`` over the score volume (Y, W, W) (Olson 2009). A
    flat direction (a corridor) gets a large variance, bounded by the search window."""
    k = (volume.shape[1] - 1) // 2
    offs = (np.arange(volume.shape[1]) - k) * resolution
    w = np.exp((volume - volume.max()) / temperature)
    w /= w.sum()
    grid_yaw, grid_y, grid_x = np.meshgrid(yaw, offs, offs, indexing="ij")
    o = np.stack([grid_x.ravel(), grid_y.ravel(), grid_yaw.ravel()], 1)
    wf = w.ravel()
    mu = wf @ o
    d = o - mu
    return (d * wf[:, None]).T @ d


def _edge_information(
    cov_world: np.ndarray, yaw_i: float, floor_xy: float, floor_yaw: float
) -> np.ndarray:
    """Information (in node i's frame) of a world-frame match covariance plus a floor."""
    c, s = np.cos(yaw_i), np.sin(yaw_i)
    rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    cov = rot @ cov_world @ rot.T + np.diag([floor_xy**2, floor_xy**2, floor_yaw**2])
    return np.linalg.inv(cov)


def sequential_edges(
    poses: np.ndarray,
    points: Sequence[np.ndarray],
    sensor_xy: np.ndarray,
    params: BackendParams,
    odometry: np.ndarray | None = None,
) -> Edges:
    """Edges ``i -> i + 1``.

    Scan matching (``seq_refine``): scan ``i + 1`` matched to the map of scan ``i`` from
    the front end's step, information from the match's score volume
    (``match_covariance``, floor ``seq_sigma_*``); where the match is weak the front end's
    step with information ``information(seq_sigma_xy, seq_sigma_yaw)``. The match
    starts from the odometry's step when ``odometry`` is given, else the front end's.
    With ``odometry`` (N, 3) also an odometry edge per step, std ``odo_frac`` of the step
    length plus ``odo_sigma_xy`` and ``odo_sigma_yaw_deg``.
    """
    p = params
    floor_yaw = np.deg2rad(p.seq_sigma_yaw_deg)
    plain = information(p.seq_sigma_xy, floor_yaw)
    edges = Edges()
    n = poses.shape[0]
    for i in range(n - 1):
        z = between(poses[i], poses[i + 1])
        info = plain
        # the odometry's step is the better guess locally (the front end can jump)
        guess = poses[i + 1] if odometry is None else oplus(poses[i], between(*odometry[i : i + 2]))
        if p.seq_refine and min(points[i + 1].shape[0], points[i].shape[0]) >= p.min_points:
            lo = max(0, i + 1 - p.seq_window)
            nodes = [q for q in range(lo, i + 1) if points[q].shape[0] > 0]
            grid = build_grid(poses, points, sensor_xy, p.fine_resolution, nodes, p)
            pose, score, vol, yaw = correlate(
                grid,
                p.fine_sigma,
                guess,
                points[i + 1],
                p.seq_search,
                p.seq_search_yaw_deg,
                p.seq_yaw_step_deg,
            )
            zr = between(poses[i], pose)
            frac = score / points[i + 1].shape[0]
            if frac >= p.seq_min_score:
                z = zr
                cov = match_covariance(vol, yaw, p.fine_resolution, p.match_temperature)
                info = _edge_information(cov, float(poses[i, 2]), p.seq_sigma_xy, floor_yaw)
        edges.add(i, i + 1, z, info, False)
    if odometry is not None:
        for i in range(n - 1):
            z = between(odometry[i], odometry[i + 1])
            sxy = p.odo_sigma_xy + p.odo_frac * float(np.hypot(z[0], z[1]))
            syaw = np.deg2rad(p.odo_sigma_yaw_deg) + p.odo_yaw_frac * abs(float(z[2]))
            edges.add(i, i + 1, z, information(sxy, syaw), False)
    return edges


def loop_candidates(
    poses: np.ndarray, i: int, dist: np.ndarray, params: BackendParams
) -> list[int]:
    """Nodes ``j`` for node ``i``: at least ``min_gap`` nodes and ``min_travel`` m of path
    back, within ``loop_radius`` of it; nearest first, each ``2 loop_window`` nodes from
    the ones before, at most ``max_candidates``."""
    p = params
    last = i - p.min_gap
    if last < 0:
        return []
    js = np.arange(0, last + 1)
    js = js[dist[i] - dist[js] >= p.min_travel]
    if js.size == 0:
        return []
    d = np.hypot(poses[js, 0] - poses[i, 0], poses[js, 1] - poses[i, 1])
    near = d <= p.loop_radius
    js, d = js[near], d[near]
    out: list[int] = []
    for j in js[np.argsort(d, kind="stable")]:
        if all(abs(int(j) - q) > 2 * p.loop_window for q in out):
            out.append(int(j))
        if len(out) >= p.max_candidates:
            break
    return out


def detect_loops(
    poses: np.ndarray,
    points: Sequence[np.ndarray],
    sensor_xy: np.ndarray,
    params: BackendParams,
    tested: set[tuple[int, int]],
    edges: Edges,
) -> int:
    """Test the loop candidates of every node (pairs in ``tested`` are skipped, keyed by
    ``(i, j // loop_window)``), add the accepted matches to ``edges`` (robust); returns
    how many were added."""
    p = params
    n = poses.shape[0]
    dist = travelled(poses)
    info = information(p.loop_sigma_xy, np.deg2rad(p.loop_sigma_yaw_deg))
    added = 0
    for i in range(n):
        if points[i].shape[0] < p.min_points:
            continue
        for j in loop_candidates(poses, i, dist, p):
            key = (i, j // p.loop_window)
            if key in tested:
                continue
            tested.add(key)
            lo, hi = max(0, j - p.loop_window), min(i - p.min_gap, j + p.loop_window)
            nodes = [q for q in range(lo, hi + 1) if points[q].shape[0] > 0]
            coarse = build_grid(poses, points, sensor_xy, p.coarse_resolution, nodes, p)
            fine = build_grid(poses, points, sensor_xy, p.fine_resolution, nodes, p)
            m = match_scan(coarse, fine, poses[i], points[i], p)
            if m.score >= p.min_score and m.second <= p.max_second:
                edges.add(j, i, between(poses[j], m.pose), info, True)
                added += 1
    return added


def keyframes(poses: np.ndarray, distance: float, yaw: float) -> np.ndarray:
    """Indices of keyframes: the first pose, then each pose at least ``distance`` m or
    ``yaw`` rad from the last keyframe (and the last pose)."""
    keep = [0]
    for q in range(1, poses.shape[0]):
        last = poses[keep[-1]]
        d = between(last, poses[q])
        if np.hypot(d[0], d[1]) >= distance or abs(d[2]) >= yaw:
            keep.append(q)
    if keep[-1] != poses.shape[0] - 1:
        keep.append(poses.shape[0] - 1)
    return np.array(keep, dtype=np.int64)


def carry(poses: np.ndarray, key: np.ndarray, key_new: np.ndarray) -> np.ndarray:
    """All poses moved rigidly with the correction of the keyframe at or before them:
    ``new = key_new ∘ (key_old⁻¹ ∘ pose)``."""
    owner = np.searchsorted(key, np.arange(poses.shape[0]), side="right") - 1
    rel = between(poses[key[owner]], poses)
    out = oplus(key_new[owner], rel)
    out[:, 2] = poses[:, 2] + wrap(out[:, 2] - poses[:, 2])
    return out


@dataclass
class BackendResult:
    """Corrected (N, 3) poses and what the back end did."""

    poses: np.ndarray
    edges: Edges
    n_loops: int
    n_loops_active: int
    rounds: list[int]


def optimise_trajectory(
    poses: np.ndarray,
    points: Sequence[np.ndarray],
    sensor_xy: np.ndarray,
    params: BackendParams | None = None,
    keyframe_distance: float = 0.0,
    keyframe_yaw: float = 0.0,
    odometry: np.ndarray | None = None,
) -> BackendResult:
    """Correct the front end's ``poses`` (N, 3) with loop closures; ``points[k]`` the
    (P, 2) vehicle-frame points of scan ``k``, ``sensor_xy`` the lidar origin in the
    vehicle frame. With ``keyframe_distance`` > 0 only keyframes are nodes (see
    ``keyframes``); the others follow their keyframe (``carry``). ``odometry`` (N, 3), the
    dead reckoning at the same stamps, adds odometry edges (``sequential_edges``).
    Loop edges enter with the DCS kernel, its ``phi`` annealed from ``dcs_anneal`` down
    to ``dcs_phi`` (graduated non-convexity: the drift is closed first, then the edges
    that disagree with the rest are switched off)."""
    p = params or BackendParams()
    poses = np.asarray(poses, dtype=np.float64)
    if keyframe_distance > 0 or keyframe_yaw > 0:
        key = keyframes(poses, keyframe_distance, keyframe_yaw or np.inf)
    else:
        key = np.arange(poses.shape[0], dtype=np.int64)
    x = poses[key].copy()
    pts = [points[q] for q in key]
    odo = None if odometry is None else np.asarray(odometry, dtype=np.float64)[key]
    edges = sequential_edges(x, pts, sensor_xy, p, odo)
    tested: set[tuple[int, int]] = set()
    rounds = []
    for _ in range(p.rounds):
        added = detect_loops(x, pts, sensor_xy, p, tested, edges)
        rounds.append(added)
        if added == 0:
            break
        for phi in (*p.dcs_anneal, p.dcs_phi):
            x = optimise(x, edges, phi, p.iterations, p.tolerance)
    w = edge_weights(x, edges, p.dcs_phi)
    n_loops = int(edges.robust.sum())
    active = int((w[edges.robust] > 0.5).sum())
    out = carry(poses, key, x)
    return BackendResult(out, edges, n_loops, active, rounds)
