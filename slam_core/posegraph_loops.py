"""Loop closure over a keyframe pose graph: candidates, matching, verification, solving.

The particle filter keeps one map built from its estimate, so the drift it gathers while
exploring stays in the map and the trajectory. This module takes the filter's poses at
keyframes (``keyframes``: every ``keyframe_distance`` m, ``keyframe_yaw`` rad or
``keyframe_time`` s) with their scans and

1. chains them with sequential edges: the filter's step (at laser-log scale refined by
   matching each keyframe's scan to the one before, ``seq_refine``) and the odometry's
   step, each with its covariance; for a car with a good gyro (``GOOD_GYRO``) the
   odometry alone, calibrated first (distance scale and gyro bias fitted to the filter's
   keyframes, ``slam_core.posegraph_odometry``) and with tight steps;
2. proposes loop candidates from the pose uncertainty: the relative uncertainty of two
   keyframes is that of a random walk in position (and in heading, bounded: the filter's
   map holds its heading) along the travelled path between them (``chain_sigma``), or,
   once loops are closed, along the shorter way through the nearest closed loop; a
   keyframe ``j`` far back along the path is a candidate of query keyframe ``i`` when
   their estimated poses are within ``gate_sigmas`` of that uncertainty (at most
   ``search_xy``);
3. matches the local cloud of ``i`` (the scans of the keyframes within ``query_half`` m of
   path, in ``i``'s frame) against a submap of the keyframes within ``submap_half`` m of
   path around ``j``: coarse correlative search over the whole gate, then fine
   (``slam_core.posegraph_match``, the engine's grid and likelihood-field kernels);
4. verifies a match three ways, so that repetitive streets do not close false loops:
   the score (``min_score`` of the points), the ambiguity (the best coarse peak outside
   ``exclusion`` of the best must be below ``max_second`` of it: two look-alike
   intersections inside the window, or a street without features along it, fail; with
   ``loop_along_sigma``, a match whose second peak lies only along the street is kept,
   its offset along the street left free and its heading loose: it still knows the
   offset across the road), and a
   Mahalanobis gate of the correction against the graph's own prediction; then the loops
   that pass must be pairwise consistent (Pairwise Consistent Measurement set
   maximisation, Mangelson et al. 2018: the cycle of two loops and the chain between
   their ends must close within its covariance): the largest consistent set is kept, and
   a loop without a consistent neighbour (another loop within ``group_travel`` m of path)
   is dropped;
5. solves the graph with GTSAM (``slam_core.posegraph.solve``; loop edges robust, their
   DCS kernel annealed from ``dcs_anneal`` to ``dcs_phi``) and repeats from 2 for a few
   ``rounds``: after a solve, candidates that were out of reach come within it; when the
   gyro is good, a kept loop between passes in opposite directions (which may match the
   wrong one of a row of look-alike objects a few metres along the road) must then agree
   with the odometry as finally calibrated (``odometry_disagrees``), else it is dropped
   and the graph solved again;
6. moves the result rigidly onto the filter's poses (``anchored``): the graph holds only
   its first node, the filter's map held the frame over the whole drive (not with the
   calibrated chain, whose tight heading holds the frame from its first node).

Poses (K, 3) [x, y, yaw] world, m and rad; scan points (P, 2) vehicle frame, m.
Deterministic: no randomness; ties are broken by index.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace

import numpy as np

from slam_core import match_pruned, se2
from slam_core import posegraph as pg
from slam_core.errors import GeometryError
from slam_core.lidar_scale import LidarScale, LidarScaleParams, lidar_scale
from slam_core.likelihood import FieldWindow
from slam_core.posegraph_bias import CHI2_1DOF_999, BiasCheck, BiasCheckParams, check_bias
from slam_core.posegraph_match import (
    KeyframeScans,
    MapModel,
    Match,
    PlacedScans,
    Search,
    build_grid,
    correlate,
    field_of,
    match,
    match_covariance,
    path_cloud,
)
from slam_core.posegraph_odometry import calibrated_odometry, odometry_calibration, travelled

CHI2_3DOF_999 = 16.27  # 99.9 % quantile of chi2 with 3 degrees of freedom
CHI2_2DOF_999 = 13.82  # ... with 2


@dataclass(frozen=True)
class BackendParams:
    """Settings of the back end (m, rad, s unless named ``_deg``); ``for_resolution``
    scales the lengths to the run's cell size (0.2 m: a car; 0.05 m: a laser log)."""

    # --- keyframes -------------------------------------------------------------------
    keyframe_distance: float = 1.0
    keyframe_yaw: float = math.radians(10.0)
    keyframe_time: float = 5.0  # a keyframe at least this often while moving
    max_nodes: int = 20000  # more keyframes: the distance grows until they fit (thinning)
    # --- sequential edges: the filter's step -------------------------------------------
    seq_sigma_xy: float = 0.02  # floor of a step's translation std
    seq_q_xy: float = 0.02**2  # plus this variance per metre of the step
    # The filter's heading is noisy but bounded (its map holds it): a loose yaw per step,
    # not a random walk, or a loop's small yaw correction would swing the chain about.
    seq_sigma_yaw_deg: float = 0.3
    seq_q_yaw: float = 0.0  # rad^2 per metre
    seq_refine: bool = False  # refine the step by matching to the keyframe before
    seq_search: float = 0.3
    seq_search_yaw_deg: float = 3.0
    seq_yaw_step_deg: float = 0.5
    seq_min_score: float = 0.3
    odo_sigma_xy: float = 0.01  # odometry edges: std floor (m) ...
    odo_frac: float = 0.03  # ... plus this fraction of the step length
    odo_sigma_yaw_deg: float = 2.0
    odo_yaw_frac: float = 0.05  # ... plus this fraction of the turn
    # Calibrate the odometry before it is chained: its distance scale (the wheels'
    # diameter error) and heading-rate bias (the gyro's) fitted to the filter's keyframes
    # (slam_core.posegraph_odometry). Calibrated, a good gyro's odometry is nearly exact
    # from keyframe to keyframe, so its edges can be tight (``GOOD_GYRO``).
    odo_calibrate: bool = False
    calibration_chord: float = 20.0  # m of path: the chords the scale is fitted over
    # ... and the scale measured by the lidar instead (scan-to-scan chords,
    # slam_core.lidar_scale), where enough pairs see along the path
    lidar_scale: bool = False
    lidar: LidarScaleParams = field(default_factory=LidarScaleParams)
    # ... and the gyro bias checked against the loop-closed graph on a chain as stiff as
    # the gyro's measured noise (slam_core.posegraph_bias): the filter's fit is replaced
    # only where the loops reject it (a filter that lost its heading)
    bias_check: bool = False
    bias: BiasCheckParams = field(default_factory=BiasCheckParams)
    # ... or calibrated after the loops are solved, to the loop-closed keyframes (a filter
    # that broke its map gives a wrong fit, the loop-closed graph does not), then the
    # graph solved again with the calibrated odometry's edges at its own noise: a step's
    # translation ``recal_sigma_xy`` m plus ``recal_frac`` of it (a wheel's white noise
    # once its scale is gone), its heading ``recal_sigma_yaw_deg`` plus a random walk of
    # ``recal_yaw_rw`` rad/sqrt(s) (a gyro's noise once its bias is gone grows with time,
    # not with the turn) plus ``recal_yaw_frac`` of the turn
    recalibrate: bool = False
    recal_sigma_xy: float = 0.002
    recal_frac: float = 0.005
    recal_sigma_yaw_deg: float = 0.05
    recal_yaw_rw: float = 0.002
    recal_yaw_frac: float = 0.0
    seq_edges: bool = True  # chain the filter's steps (without: odometry and loops only)
    # --- uncertainty along the chain (gating) ------------------------------------------
    chain_q_xy: float = 0.05**2  # m^2 per metre of path
    chain_q_yaw: float = math.radians(0.05) ** 2  # rad^2 per metre of path ...
    chain_max_yaw_deg: float = 1.0  # ... up to this std (the map bounds the heading error)
    gate_sigmas: float = 3.0
    # --- loop candidates ---------------------------------------------------------------
    min_travel: float = 20.0  # path between j and i
    query_spacing: float = 4.0  # a query keyframe every this many metres of path
    query_half: float = 2.0  # the query cloud: keyframes within this of path
    query_points: int = 400  # at most this many query points (evenly subsampled)
    submap_half: float = 10.0  # the submap: keyframes within this of path around j
    max_candidates: int = 2  # distinct earlier visits per query per round
    # candidates matched on this many threads (the numba matcher and OpenCV's distance
    # transform release the GIL); the loops found do not depend on it
    threads: int = 2
    # --- matching ----------------------------------------------------------------------
    coarse_resolution: float = 0.4
    coarse_sigma: float = 0.6
    search_xy: float = 8.0  # largest +- of the coarse search (and of the gate)
    min_search_xy: float = 1.0
    search_yaw_deg: float = 8.0
    coarse_yaw_step_deg: float = 1.0
    fine_resolution: float = 0.2
    fine_sigma: float = 0.4
    fine_search: float = 0.8
    fine_search_yaw_deg: float = 1.5
    fine_yaw_step_deg: float = 0.25
    match_temperature: float = 1.0  # score units (points) of a step match's covariance
    # --- verification ------------------------------------------------------------------
    min_points: int = 40
    min_score: float = 0.5  # fine score / number of points
    max_second: float = 0.8  # second best coarse peak / best
    exclusion: float = 2.0  # the second best is sought outside this (m, in x or y) ...
    exclusion_yaw_deg: float = 4.0  # ... or this far in yaw
    mahalanobis: float = CHI2_3DOF_999
    pcm: float = CHI2_3DOF_999
    group_travel: float = 30.0  # a loop needs a consistent one within this much path
    pcm_travel: float = 300.0  # loops farther apart are not compared
    loop_sigma_xy: float = 0.2
    loop_sigma_yaw_deg: float = 0.5
    # a match ambiguous only along the track (its second peak, outside ``exclusion``
    # across the query's heading or ``exclusion_yaw_deg`` in yaw, is below
    # ``max_second``: a street of uniform facades, passed again in either direction)
    # still knows the offset across the road: it is kept with this std along the street
    # (m; large: the offset it found there is arbitrary, and at 10 m its pull bent the
    # held-out grid 10 Hz s4 drive 0.09 -> 0.64 m; 0: such matches are rejected) ...
    loop_along_sigma: float = 0.0
    # ... and a yaw std in the graph of at least this (deg): its heading, from two long
    # lines, was biased by 0.1-0.2 deg on the independent simulator's blocks (at the
    # other loops' 1 deg, blocks 20 Hz s2 went 0.139 -> 0.150 of DR; at 3, 0.083)
    loop_along_sigma_yaw_deg: float = 0.0
    # the loops' yaw std in the graph (verification and PCM keep ``loop_sigma_yaw_deg``):
    # against a calibrated gyro's chain a loop's yaw, matched from a 2 m query cloud (off
    # by up to 1.3 deg on the matrix), is the weaker heading (``GOOD_GYRO``)
    loop_solve_sigma_yaw_deg: float = 0.5
    # a loop between passes in opposite directions matches the other faces of what it
    # sees (a pole's, a tree's: a beam hits the face towards the sensor), which shifts it
    # along the road (0.13-0.19 m on the matrix's mixed and suburb 100 Hz s3): its
    # along-track variance in the graph grows by this std squared (m; 0: off)
    loop_opposite_sigma_along: float = 0.0
    # ... and may match the wrong one of a row of look-alike objects a few metres along
    # (3-5 m on the matrix and held-out drives, always along the road, second peaks
    # 0.66-0.80: as ambiguous as true opposite-pass matches). With a good gyro, the
    # odometry calibrated at the end (after the bias check) knows a loop's relative pose
    # far better than the filter: off by at most 0.03 m per sqrt(m) of path on the true
    # loops of 8 cells, the false ones by 0.08-0.12. So a kept opposite-pass loop must
    # agree with it within a random walk of this many m^2 per metre of path (chi2, 2
    # dof), or it is dropped and the graph solved again (0: off)
    loop_opposite_odo_q_xy: float = 0.0
    # --- optimisation ------------------------------------------------------------------
    dcs_phi: float = 5.0
    dcs_anneal: tuple[float, ...] = (1e4, 1e3, 1e2)
    rounds: int = 3
    anchor: bool = True  # move the result rigidly onto the filter's path (``anchored``)
    anchor_decay: float = np.inf  # m of path: weight of a pose in the anchoring, 1 / (1 + s / this)
    map_model: MapModel = field(default_factory=MapModel)

    @classmethod
    def for_resolution(cls, resolution: float, **overrides: object) -> BackendParams:
        """Lengths in proportion to the cell size (the defaults are those of 0.2 m)."""
        f = resolution / 0.2
        lengths = (
            "keyframe_distance",
            "seq_sigma_xy",
            "min_travel",
            "query_spacing",
            "query_half",
            "submap_half",
            "coarse_resolution",
            "coarse_sigma",
            "search_xy",
            "min_search_xy",
            "fine_resolution",
            "fine_sigma",
            "fine_search",
            "exclusion",
            "loop_sigma_xy",
            "group_travel",
            "pcm_travel",
        )
        base = cls()
        scaled: dict[str, object] = {k: getattr(base, k) * f for k in lengths}
        if resolution <= 0.1:
            # a laser log's: short dense scans, so refine the steps by scan matching; a
            # filter that may break its map in tight rooms, so a wider uncertainty; long
            # plain corridors make true loops look ambiguous, so a looser second-peak test
            # (0.9: ACES 0.164/0.145/0.145 -> 0.130/0.104/0.122 m over drift seeds 0-2,
            # Intel unchanged within 0.004 m; PCM and the gate catch what it lets through).
            # Corridors walked once are bent by the steps' heading, so the odometry is
            # calibrated after the loops and carries the heading and distance at its own
            # noise, and the steps' covariance is taken at temperature 2 (at 1 it is
            # overconfident against the reference: 0.4 deg rms step heading errors):
            # ACES 0.130/0.104/0.122 -> 0.076/0.049/0.068 m (bench/RESULTS.md, session 8)
            scaled.update(
                recalibrate=True,
                match_temperature=2.0,
                max_second=0.9,
                seq_refine=True,
                chain_q_xy=0.1**2,
                chain_q_yaw=math.radians(0.2) ** 2,
                chain_max_yaw_deg=5.0,
                search_xy=3.0,
                search_yaw_deg=10.0,
            )
        return replace(base, **{**scaled, **overrides})  # type: ignore[arg-type]


# A car whose gyro holds its heading (the run's heading prior is on: the car profile's
# good-gyro settings): the odometry, calibrated, is the chain, with tight steps (a few mm
# and 0.01 deg per keyframe, against the filter's 2-3 cm and 0.3 deg), and the graph keeps
# its own frame (its first node, where the odometry starts) rather than the filter's.
# bench/RESULTS.md, session 5; the loops' looser yaw in the graph: session 8; the
# opposite-pass loops' looser along-track: session 9; matches ambiguous only along the
# street kept, along-track free: session 13.
GOOD_GYRO: dict[str, object] = {
    "odo_calibrate": True,
    "lidar_scale": True,
    "bias_check": True,
    "seq_edges": False,
    "odo_sigma_xy": 0.003,
    "odo_frac": 0.005,
    "odo_sigma_yaw_deg": 0.01,
    "odo_yaw_frac": 0.001,
    "anchor": False,
    "loop_solve_sigma_yaw_deg": 1.0,
    "loop_opposite_sigma_along": 1.0,
    "loop_opposite_odo_q_xy": 0.015**2,
    "loop_along_sigma": 1000.0,
    "loop_along_sigma_yaw_deg": 3.0,
}


# --- keyframes --------------------------------------------------------------------------
def keyframes(
    poses: np.ndarray,
    distance: float,
    yaw: float,
    t_ns: np.ndarray | None = None,
    time_s: float = np.inf,
) -> np.ndarray:
    """(K,) indices of keyframes of ``poses`` (N, 3): the first pose, then each pose at
    least ``distance`` m or ``yaw`` rad from the last keyframe, or ``time_s`` after it
    (``t_ns`` (N,) stamps) if it moved at all; and the last pose."""
    xs, ys, th = poses[:, 0].tolist(), poses[:, 1].tolist(), poses[:, 2].tolist()
    ts = (t_ns.astype(np.float64) * 1e-9).tolist() if t_ns is not None else [0.0] * len(xs)
    keep = [0]
    k = 0
    for q in range(1, len(xs)):
        d = math.hypot(xs[q] - xs[k], ys[q] - ys[k])
        turn = abs((th[q] - th[k] + math.pi) % (2 * math.pi) - math.pi)
        if d >= distance or turn >= yaw or (ts[q] - ts[k] >= time_s and d + turn > 1e-3):
            keep.append(q)
            k = q
    if keep[-1] != len(xs) - 1:
        keep.append(len(xs) - 1)
    return np.array(keep, dtype=np.int64)


def thinned_keyframes(
    poses: np.ndarray, t_ns: np.ndarray, params: BackendParams
) -> tuple[np.ndarray, float]:
    """Keyframes (``keyframes``) and the distance used: ``keyframe_distance``, grown until
    there are at most ``max_nodes`` (a long drive is thinned, never refused)."""
    p = params
    d = p.keyframe_distance
    while True:
        key = keyframes(poses, d, p.keyframe_yaw, t_ns, p.keyframe_time)
        if key.shape[0] <= p.max_nodes:
            return key, d
        d *= 1.25 * key.shape[0] / p.max_nodes


def carry(poses: np.ndarray, key: np.ndarray, key_new: np.ndarray) -> np.ndarray:
    """All (N, 3) ``poses`` moved with the correction of the keyframes ``key`` (K,),
    corrected to ``key_new`` (K, 3): linear in path between the corrections of the
    keyframes before and after each pose, so the trajectory stays continuous."""
    n = poses.shape[0]
    after = np.clip(np.searchsorted(key, np.arange(n), side="left"), 0, key.shape[0] - 1)
    before = np.clip(after - 1, 0, None)
    before = np.where(key[after] == np.arange(n), after, before)
    dist = travelled(poses)
    span = dist[key[after]] - dist[key[before]]
    w = np.where(span > 0, (dist - dist[key[before]]) / np.where(span > 0, span, 1.0), 0.0)
    w = np.clip(w, 0.0, 1.0)[:, None]
    via_before = se2.compose(key_new[before], se2.between(poses[key[before]], poses))
    via_after = se2.compose(key_new[after], se2.between(poses[key[after]], poses))
    d = via_after - via_before
    d[:, 2] = se2.wrap(d[:, 2])
    out = via_before + w * d
    out[:, 2] = poses[:, 2] + se2.wrap(out[:, 2] - poses[:, 2])
    return out


# --- uncertainty ------------------------------------------------------------------------
def chain_sigma(travel: np.ndarray | float, params: BackendParams) -> tuple[np.ndarray, np.ndarray]:
    """(position std (m), yaw std (rad)) of the relative pose of two keyframes ``travel``
    m of path apart: a random walk in position (``chain_q_xy``) and in heading
    (``chain_q_yaw``, bounded by ``chain_max_yaw_deg``: the filter's map holds its heading,
    so its position error grows about as the square root of the path, bench/RESULTS.md)."""
    d = np.abs(np.asarray(travel, dtype=np.float64))
    var_yaw = np.minimum(params.chain_q_yaw * d, math.radians(params.chain_max_yaw_deg) ** 2)
    return np.sqrt(params.chain_q_xy * d), np.sqrt(var_yaw)


def chain_cov(travel: np.ndarray, params: BackendParams) -> np.ndarray:
    """(..., 3, 3) diagonal covariances of ``chain_sigma``."""
    s_pos, s_yaw = chain_sigma(travel, params)
    out = np.zeros((*np.shape(travel), 3, 3))
    out[..., 0, 0] = out[..., 1, 1] = s_pos**2
    out[..., 2, 2] = s_yaw**2 + 1e-12
    return out


def effective_travel(dist: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """(K,) path from each keyframe to the nearest keyframe in ``anchors`` (the ends of
    closed loops; inf without any): the chain uncertainty through a closed loop."""
    if anchors.size == 0:
        return np.full(dist.shape[0], np.inf)
    a = np.sort(dist[np.unique(anchors)])
    pos = np.searchsorted(a, dist)
    lo = np.abs(dist - a[np.clip(pos - 1, 0, a.size - 1)])
    hi = np.abs(a[np.clip(pos, 0, a.size - 1)] - dist)
    return np.minimum(lo, hi)


# --- graph ------------------------------------------------------------------------------
def sequential_edges(
    scans: KeyframeScans, params: BackendParams, odometry: np.ndarray | None = None
) -> pg.Edges:
    """Edges ``k -> k + 1`` between keyframes: the filter's step (std floor ``seq_sigma_*``
    plus ``seq_q_*`` per metre), refined by scan matching with ``seq_refine`` (scan ``k + 1``
    on the field of scan ``k``, from the odometry's step; information from the score
    volume); with ``odometry`` (K, 3) also the odometry's step."""
    p = params
    poses = scans.poses
    n = poses.shape[0]
    z = se2.between(poses[:-1], poses[1:])
    length = np.hypot(z[:, 0], z[:, 1])
    var_yaw = math.radians(p.seq_sigma_yaw_deg) ** 2 + p.seq_q_yaw * length
    info = pg.informations(p.seq_sigma_xy**2 + p.seq_q_xy * length, var_yaw)
    if p.seq_refine:
        _refine_steps(scans, p, odometry, z, info)
    edges = pg.Edges()
    if p.seq_edges or odometry is None:
        edges.extend(np.arange(n - 1), np.arange(1, n), z, info, pg.SEQUENTIAL)
    if odometry is not None:
        edges = edges.joined(odometry_edges(odometry, p))
    return edges


def odometry_edges(
    odometry: np.ndarray, params: BackendParams, dt: np.ndarray | None = None
) -> pg.Edges:
    """Edges ``k -> k + 1``: the odometry's (K, 3) steps, std ``odo_sigma_xy`` plus
    ``odo_frac`` of the step and ``odo_sigma_yaw_deg`` plus ``odo_yaw_frac`` of the turn;
    for odometry calibrated after the loops (``dt`` (K-1,) the steps' durations, s) the
    ``recal_*`` ones, the heading a random walk of ``recal_yaw_rw`` rad/sqrt(s) (a gyro's
    noise, once its bias is gone, grows with time, not with the turn)."""
    p = params
    n = odometry.shape[0]
    zo = se2.between(odometry[:-1], odometry[1:])
    length = np.hypot(zo[:, 0], zo[:, 1])
    if dt is None:
        sxy = p.odo_sigma_xy + p.odo_frac * length
        syaw = math.radians(p.odo_sigma_yaw_deg) + p.odo_yaw_frac * np.abs(zo[:, 2])
    else:
        sxy = p.recal_sigma_xy + p.recal_frac * length
        syaw = np.sqrt(math.radians(p.recal_sigma_yaw_deg) ** 2 + p.recal_yaw_rw**2 * dt)
        syaw = syaw + p.recal_yaw_frac * np.abs(zo[:, 2])
    edges = pg.Edges()
    edges.extend(
        np.arange(n - 1), np.arange(1, n), zo, pg.informations(sxy**2, syaw**2), pg.ODOMETRY
    )
    return edges


def _refine_steps(
    scans: KeyframeScans,
    p: BackendParams,
    odometry: np.ndarray | None,
    z: np.ndarray,
    info: np.ndarray,
) -> None:
    """Replace the steps ``z`` (K-1, 3) and their ``info`` in place by scan matches."""
    poses, points = scans.poses, scans.points
    search = Search(
        p.fine_resolution, p.fine_sigma, p.seq_search, p.seq_search_yaw_deg, p.seq_yaw_step_deg
    )
    pad = int(math.ceil(p.seq_search / p.fine_resolution)) + 3
    floor_yaw = math.radians(p.seq_sigma_yaw_deg)
    for k in range(poses.shape[0] - 1):
        if min(points[k + 1].shape[0], points[k].shape[0]) < p.min_points:
            continue
        guess = (
            poses[k + 1]
            if odometry is None
            else se2.compose(poses[k], se2.between(*odometry[k : k + 2]))
        )
        grid = build_grid(scans, p.fine_resolution, [k], p.map_model)
        pose, score, vol, yaw = correlate(
            field_of(grid, p.fine_sigma, pad), search, guess, points[k + 1]
        )
        if score / points[k + 1].shape[0] < p.seq_min_score:
            continue
        z[k] = se2.between(poses[k], pose)
        cov_world = match_covariance(vol, yaw, p.fine_resolution, p.match_temperature)
        c, s = math.cos(poses[k, 2]), math.sin(poses[k, 2])
        rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        floor = np.diag([p.seq_sigma_xy**2, p.seq_sigma_xy**2, floor_yaw**2])
        info[k] = np.linalg.inv(rot @ cov_world @ rot.T + floor)


@dataclass(frozen=True)
class Loop:
    """A verified loop hypothesis: ``z`` (3,) keyframe ``i``'s pose in keyframe ``j``'s
    frame (``j`` earlier), ``cov`` (3, 3) its covariance in ``j``'s frame."""

    j: int
    i: int
    z: np.ndarray
    cov: np.ndarray
    along_only: bool = False  # ambiguous along the track: ``cov`` leaves that offset free


@dataclass
class LoopStats:
    """Counts of what loop detection did (summed over rounds)."""

    queries: int = 0
    candidates: int = 0
    matched: int = 0
    weak: int = 0
    ambiguous: int = 0
    mahalanobis: int = 0
    odometry: int = 0
    inconsistent: int = 0
    accepted: int = 0
    along_only: int = 0  # of the accepted
    rounds: list[int] = field(default_factory=list)

    def as_dict(self) -> dict[str, object]:
        return {
            "queries": self.queries,
            "candidates": self.candidates,
            "matched": self.matched,
            "rejected_weak": self.weak,
            "rejected_ambiguous": self.ambiguous,
            "rejected_mahalanobis": self.mahalanobis,
            "rejected_odometry": self.odometry,
            "rejected_inconsistent": self.inconsistent,
            "accepted": self.accepted,
            "accepted_along_only": self.along_only,
            "accepted_per_round": list(self.rounds),
        }


# a submap's coarse and fine likelihood fields, and the coarse one max-dilated for the
# pruned coarse search (``match_pruned.dilate``)
SubmapFields = tuple[FieldWindow, FieldWindow, np.ndarray]


class Submaps:
    """Likelihood fields (coarse, fine, coarse dilated) of submaps around keyframes, built
    on demand and kept for the few most recent (queries along a revisit hit the same ones)."""

    def __init__(
        self, scans: KeyframeScans, dist: np.ndarray, params: BackendParams, keep: int = 12
    ) -> None:
        self.scans, self.dist, self.p, self.keep = scans, dist, params, keep
        self._cache: OrderedDict[int, SubmapFields | None] = OrderedDict()

    def centre(self, j: int) -> int:
        """The submap used for candidate ``j``: the one centred on the keyframe at the
        nearest multiple of ``submap_half`` m of path (neighbouring candidates share it)."""
        step = self.p.submap_half
        target = round(self.dist[j] / step) * step
        return int(np.clip(np.searchsorted(self.dist, target), 0, self.dist.shape[0] - 1))

    def fields(self, c: int) -> SubmapFields | None:
        if c in self._cache:
            self._cache.move_to_end(c)
            return self._cache[c]
        p = self.p
        # the scans reach far beyond the search window, so a look-alike place inside it
        # is in the submap too and shows as a second peak
        reach = p.submap_half + p.query_spacing
        near = np.nonzero(np.abs(self.dist - self.dist[c]) <= reach)[0]
        nodes = [q for q in near.tolist() if self.scans.points[q].shape[0] >= p.min_points]
        out = None
        if nodes:
            pad_c = int(math.ceil(p.search_xy / p.coarse_resolution)) + 3
            pad_f = int(math.ceil(p.fine_search / p.fine_resolution)) + 3
            coarse = build_grid(self.scans, p.coarse_resolution, nodes, p.map_model)
            fine = build_grid(self.scans, p.fine_resolution, nodes, p.map_model)
            window = field_of(coarse, p.coarse_sigma, pad_c)
            out = (
                window,
                field_of(fine, p.fine_sigma, pad_f),
                match_pruned.dilate(window.field, match_pruned.BLOCK),
            )
        self._cache[c] = out
        if len(self._cache) > self.keep:
            self._cache.popitem(last=False)
        return out


def loop_candidates(
    poses: np.ndarray,
    i: int,
    dist: np.ndarray,
    reach: np.ndarray,
    params: BackendParams,
) -> list[int]:
    """Earlier keyframes ``j`` for query ``i``: at least ``min_travel`` m of path back (and
    beyond the reach of ``j``'s submap) and within ``reach[j]`` m of it; the nearest of
    each distinct earlier visit (runs of consecutive candidates), nearest visits first, at
    most ``max_candidates``."""
    p = params
    # so far back that neither the submap nor the query cloud holds the other's scans
    back = max(p.min_travel, 1.5 * p.submap_half + p.search_xy + p.query_half)
    js = np.nonzero(dist[i] - dist[:i] >= back)[0]
    if js.size == 0:
        return []
    d = np.hypot(poses[js, 0] - poses[i, 0], poses[js, 1] - poses[i, 1])
    near = d <= reach[js]
    js, d = js[near], d[near]
    if js.size == 0:
        return []
    visit = np.concatenate([[0], np.cumsum(np.diff(dist[js]) > 2 * p.submap_half)])
    best: dict[int, tuple[float, int]] = {}
    for v, j, dj in zip(visit.tolist(), js.tolist(), d.tolist(), strict=True):
        if v not in best or dj < best[v][0]:
            best[v] = (dj, j)
    ranked = sorted(best.values())
    return [j for _, j in ranked[: p.max_candidates]]


def _query_cloud(scans: PlacedScans, dist: np.ndarray, i: int, p: BackendParams) -> np.ndarray:
    cell = p.coarse_resolution / 2.0
    return path_cloud(scans, dist, i, p.query_half, cell, p.query_points)


def verify_match(
    m: Match,
    guess: np.ndarray,
    prior_cov: np.ndarray,
    params: BackendParams,
) -> str | None:
    """Why the match ``m`` of a query predicted at ``guess`` (3,) with covariance
    ``prior_cov`` (3, 3, world frame) is rejected ('weak', 'ambiguous', 'mahalanobis'),
    or None if it passes."""
    p = params
    if m.score < p.min_score:
        return "weak"
    along = along_only(m, p)
    if m.second > p.max_second and not along:
        return "ambiguous"
    e = m.pose - guess
    e[2] = float(se2.wrap(e[2]))
    cov = prior_cov + np.diag(
        [p.loop_sigma_xy**2, p.loop_sigma_xy**2, math.radians(p.loop_sigma_yaw_deg) ** 2]
    )
    if along:  # the query's heading is along the street
        _free_along(cov, float(guess[2]), p.loop_along_sigma)
    if float(e @ np.linalg.solve(cov, e)) > p.mahalanobis:
        return "mahalanobis"
    return None


def along_only(m: Match, params: BackendParams) -> bool:
    """Whether the match ``m`` is ambiguous along the track only, and such matches are
    kept (``loop_along_sigma``)."""
    p = params
    return p.loop_along_sigma > 0 and m.second > p.max_second >= m.second_across


def along_axis(z: np.ndarray) -> float:
    """The street's direction (rad, in the earlier keyframe's frame) of a loop ``z`` (3,):
    half way between the two passes' headings as axes (either direction of travel)."""
    return 0.5 * math.remainder(float(z[2]), math.pi)


def across_street(z: np.ndarray, offset: np.ndarray) -> float:
    """The component of ``offset`` (2,), in the earlier keyframe's frame, across the
    street of the loop ``z`` (3,) (``along_axis``)."""
    a = along_axis(z) + math.pi / 2
    return float(offset @ np.array([math.cos(a), math.sin(a)]))


def _free_along(cov: np.ndarray, angle: float, sigma: float) -> None:
    """Add ``sigma`` squared to the position block of ``cov`` (3, 3), in place, along the
    direction ``angle`` (rad, ``cov``'s frame)."""
    u = np.array([math.cos(angle), math.sin(angle)])
    cov[:2, :2] += sigma**2 * np.outer(u, u)


def odometry_disagrees(
    loop: Loop, odometry: np.ndarray, dist: np.ndarray, params: BackendParams
) -> bool:
    """Whether ``loop``, between passes in opposite directions, moves its keyframes off
    the calibrated ``odometry``'s (K, 3) relative pose by more than a random walk of
    ``loop_opposite_odo_q_xy`` over the path between them allows (plus the loop's own
    ``loop_sigma_xy``); always False for a same-direction loop or with the gate off."""
    p = params
    if p.loop_opposite_odo_q_xy <= 0 or math.cos(loop.z[2]) >= 0:
        return False
    e = loop.z[:2] - se2.between(odometry[loop.j], odometry[loop.i])[:2]
    var = p.loop_opposite_odo_q_xy * float(dist[loop.i] - dist[loop.j]) + p.loop_sigma_xy**2
    if loop.along_only:  # its offset along the street is not measured
        return across_street(loop.z, e) ** 2 / var > CHI2_1DOF_999
    return float(e @ e) / var > CHI2_2DOF_999


def pairwise_consistency(
    loops: Sequence[Loop], poses: np.ndarray, dist: np.ndarray, params: BackendParams
) -> np.ndarray:
    """(H, H) bool: loops ``a`` and ``b`` are consistent when the cycle ``j_a -> i_a`` (loop
    a), ``i_a -> i_b`` (the graph's estimate), ``i_b -> j_b`` (loop b reversed), ``j_b ->
    j_a`` (estimate) closes within its covariance (``pcm`` chi2): the loops' covariances
    plus the chain's over the path between their ends. Pairs more than ``pcm_travel`` m of
    path apart at either end are taken as consistent (the chain between them is too
    uncertain to tell)."""
    h = len(loops)
    ja = np.array([lp.j for lp in loops], dtype=np.int64)
    ia = np.array([lp.i for lp in loops], dtype=np.int64)
    z = np.array([lp.z for lp in loops]).reshape(h, 3)
    cov = np.array([lp.cov for lp in loops]).reshape(h, 3, 3)
    ok = np.ones((h, h), dtype=bool)
    for a in range(h):  # one row at a time: memory O(H)
        b = np.nonzero(
            (np.abs(dist[ia] - dist[ia[a]]) <= params.pcm_travel)
            & (np.abs(dist[ja] - dist[ja[a]]) <= params.pcm_travel)
        )[0]
        # pose of j_a in the frame of j_a, walked round the cycle: identity if consistent
        x = np.broadcast_to(z[a], (b.size, 3))
        x = se2.compose(x, se2.between(poses[ia[a]], poses[ia[b]]))
        x = se2.compose(x, se2.inverse(z[b]))
        x = se2.compose(x, se2.between(poses[ja[b]], poses[ja[a]]))
        x[:, 2] = se2.wrap(x[:, 2])
        total = cov[a] + cov[b]
        total += chain_cov(dist[ia[a]] - dist[ia[b]], params)
        total += chain_cov(dist[ja[a]] - dist[ja[b]], params)
        chi2 = np.einsum("ea,ea->e", x, np.linalg.solve(total, x[..., None])[..., 0])
        ok[a, b] = chi2 <= params.pcm
    return ok


def consistent_set(
    loops: Sequence[Loop], poses: np.ndarray, dist: np.ndarray, params: BackendParams
) -> np.ndarray:
    """(H,) bool: the loops kept: a large pairwise consistent set (greedy maximum clique:
    by consistency degree, then index), each with a consistent loop within
    ``group_travel`` m of path (a lone match is not trusted)."""
    h = len(loops)
    if h == 0:
        return np.zeros(0, dtype=bool)
    ok = pairwise_consistency(loops, poses, dist, params)
    ok &= ok.T
    order = np.lexsort((np.arange(h), -ok.sum(axis=1)))
    keep = np.zeros(h, dtype=bool)
    for a in order.tolist():
        if ok[a, keep].all():
            keep[a] = True
    ia = np.array([lp.i for lp in loops])
    near = np.abs(dist[ia][:, None] - dist[ia][None, :]) <= params.group_travel
    np.fill_diagonal(near, False)
    grouped = (ok & near & keep[None, :]).any(axis=1)
    return keep & grouped


@dataclass
class BackendResult:
    """Corrected (K, 3) keyframe poses, the graph, what loop detection did, and the
    odometry's calibration."""

    poses: np.ndarray
    edges: pg.Edges
    loops: list[Loop]
    stats: LoopStats
    n_active: int
    # (distance scale, heading-rate bias rad/s) the odometry was calibrated with
    calibration: tuple[float, float] | None = None
    lidar: LidarScale | None = None  # the lidar's measurement of the scale, if made
    bias: BiasCheck | None = None  # the gyro bias's check against the graph, if made


def optimise_keyframes(
    scans: KeyframeScans,
    params: BackendParams,
    odometry: np.ndarray | None = None,
    t_s: np.ndarray | None = None,
    gyro_noise: float | None = None,
) -> BackendResult:
    """Correct the keyframes' poses (K, 3) by loop closure (see the module docstring);
    ``odometry`` (K, 3): dead reckoning at the keyframes (adds odometry edges), calibrated
    first with ``odo_calibrate`` (needs the keyframes' stamps ``t_s`` (K,) s); with
    ``bias_check`` and the gyro's angle random walk ``gyro_noise`` (rad/sqrt(s)), the
    calibration's bias checked against the loops."""
    p = params
    raw_odometry = odometry
    poses, points = scans.poses, scans.points
    x = np.asarray(poses, dtype=np.float64).copy()
    dist = travelled(x)  # path is measured on the filter's poses, fixed over rounds
    stats = LoopStats()
    loops: list[Loop] = []
    tested: set[tuple[int, int]] = set()
    queries = np.unique(np.searchsorted(dist, np.arange(0.0, dist[-1] + 1e-9, p.query_spacing)))
    queries = queries[queries < x.shape[0]]

    def detect(at: np.ndarray, known: list[Loop]) -> list[Loop]:
        """One round's new loops from the poses ``at``, beside the ``known`` ones."""
        submaps = Submaps(scans.at(at), dist, p)
        anchors = np.array([q for lp in known for q in (lp.i, lp.j)], dtype=np.int64)
        to_anchor = effective_travel(dist, anchors)
        return _detect(at, points, dist, to_anchor, queries, submaps, tested, stats, p)

    calibration = None
    measured: LidarScale | None = None
    first: list[Loop] | None = None  # the first round's loops, when found early
    if odometry is not None and p.odo_calibrate:
        if t_s is None:
            raise GeometryError("odometry calibration needs the keyframes' stamps")
        calibration = odometry_calibration(odometry, x, t_s, p.calibration_chord)
        if p.lidar_scale:
            # the first round's matching sees only the filter's poses, not the odometry:
            # it runs while the lidar measures the scale (both mostly outside the GIL)
            with ThreadPoolExecutor(1) as pool:
                job = pool.submit(lidar_scale, odometry, t_s, calibration[1], points, p.lidar)
                first = detect(x, loops) if p.rounds > 0 else None
                measured = job.result()
            if measured.scale is not None:
                calibration = (measured.scale, calibration[1])
        odometry = calibrated_odometry(odometry, t_s, *calibration)
    base = sequential_edges(scans.at(x), p, odometry)
    edges = base
    for r in range(p.rounds):
        new = first if r == 0 and first is not None else detect(x, loops)
        if not new:
            stats.rounds.append(0)
            break
        candidates = loops + new
        keep = consistent_set(candidates, x, dist, p)
        stats.inconsistent += int((~keep[len(loops) :]).sum())
        # a loop kept in an earlier round stays unless the new set contradicts it
        loops = [lp for lp, k in zip(candidates, keep, strict=True) if k]
        stats.rounds.append(int(keep[len(candidates) - len(new) :].sum()))
        edges = with_loops(base, loops, p)
        x = _solve_annealed(x, edges, p)
    if p.recalibrate and raw_odometry is not None and t_s is not None and loops:
        # the calibration fitted to the loop-closed keyframes, its chain re-solved (more
        # rounds of detection after it, or afresh from the filter's poses, found no
        # better loops on ACES: bench/RESULTS.md, session 8)
        calibration = odometry_calibration(raw_odometry, x, t_s, p.calibration_chord)
        odometry = calibrated_odometry(raw_odometry, t_s, *calibration)
        steps = base.subset(base.kind != pg.ODOMETRY)
        base = steps.joined(odometry_edges(odometry, p, np.diff(t_s)))
        edges = with_loops(base, loops, p)
        x = _solve_annealed(x, edges, p)
    checked = None
    if p.bias_check and calibration is not None and loops and gyro_noise is not None:
        assert raw_odometry is not None and t_s is not None  # calibration needs them
        chain_params = replace(p, seq_edges=False, seq_refine=False)

        def chain(odo: np.ndarray) -> pg.Edges:
            return sequential_edges(scans.at(x), chain_params, odo)

        loop_edges = with_loops(pg.Edges(), loops, p)
        checked = check_bias(
            raw_odometry, t_s, calibration[0], calibration[1], chain, loop_edges, x,
            gyro_noise, p.dcs_phi, p.bias,
        )  # fmt: skip
        if checked.replaced:
            calibration = (calibration[0], checked.bias)
            odometry = calibrated_odometry(raw_odometry, t_s, *calibration)
            base = sequential_edges(scans.at(x), p, odometry)
            edges = with_loops(base, loops, p)
            x = _solve_annealed(x, edges, p)
    if p.loop_opposite_odo_q_xy > 0 and odometry is not None and calibration is not None:
        # opposite-pass loops checked against the odometry as finally calibrated, not as
        # fitted to the filter (whose bias is wrong where the check replaced it: gating on
        # that one rejected true loops on the matrix's s2 drives); what the check drops
        # had a say in the rounds and in the bias check, the re-solve has the rest
        fit = [lp for lp in loops if not odometry_disagrees(lp, odometry, dist, p)]
        stats.odometry = len(loops) - len(fit)
        if fit and len(fit) < len(loops):
            edges = with_loops(base, fit, p)
            x = _solve_annealed(x, edges, p)
        loops = fit
    stats.accepted = len(loops)
    stats.along_only = sum(lp.along_only for lp in loops)
    if calibration is not None and not loops:
        # no loop was solved: the calibrated chain alone
        edges = base
        x = pg.solve(x, edges, p.dcs_phi)
    if loops and p.anchor:
        weights = 1.0 / (1.0 + dist / p.anchor_decay)
        x = anchored(x, np.asarray(poses, dtype=np.float64), weights)
    w = pg.edge_weights(x, edges, p.dcs_phi)
    n_active = int((w[edges.robust] > 0.5).sum())
    return BackendResult(x, edges, loops, stats, n_active, calibration, measured, checked)


def _solve_annealed(x: np.ndarray, edges: pg.Edges, p: BackendParams) -> np.ndarray:
    """The graph solved with the loops' DCS parameter annealed down to ``dcs_phi``."""
    return pg.solve_annealed(x, edges, (*p.dcs_anneal, p.dcs_phi))


def anchored(corrected: np.ndarray, reference: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """``corrected`` (K, 3) moved rigidly onto ``reference`` (K, 3): weighted least squares
    over the positions, ``weights`` (K,). The graph holds only its first node, so a small
    turn early in the chain costs it almost nothing yet swings the far end; the filter's
    map held the frame over the drive, so its poses fix these three degrees of freedom
    better, the more so the closer to the start (less drift)."""
    w = weights / weights.sum()
    mu_c = w @ corrected[:, :2]
    mu_r = w @ reference[:, :2]
    cov = ((reference[:, :2] - mu_r) * w[:, None]).T @ (corrected[:, :2] - mu_c)
    angle = math.atan2(cov[1, 0] - cov[0, 1], cov[0, 0] + cov[1, 1])
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    out = corrected.copy()
    out[:, :2] = (corrected[:, :2] - mu_c) @ rot.T + mu_r
    out[:, 2] = corrected[:, 2] + angle
    return out


def with_loops(base: pg.Edges, loops: Sequence[Loop], p: BackendParams) -> pg.Edges:
    """``base`` and the ``loops``, whose yaw variance is at least that of
    ``loop_solve_sigma_yaw_deg`` in the graph (of an along-only loop, of
    ``loop_along_sigma_yaw_deg``), and, for loops between passes in opposite directions,
    whose along-track variance grows by ``loop_opposite_sigma_along`` squared."""
    edges = pg.Edges(base.i, base.j, base.z, base.info, base.kind)
    if loops:
        cov = np.array([lp.cov for lp in loops])
        cov[:, 2, 2] = np.maximum(cov[:, 2, 2], math.radians(p.loop_solve_sigma_yaw_deg) ** 2)
        along = np.array([lp.along_only for lp in loops])
        cov[along, 2, 2] = np.maximum(
            cov[along, 2, 2], math.radians(p.loop_along_sigma_yaw_deg) ** 2
        )
        # along-track is the x axis of j's frame (an along-only loop's is free already)
        opposite = np.array([math.cos(lp.z[2]) < 0 and not lp.along_only for lp in loops])
        cov[opposite, 0, 0] += p.loop_opposite_sigma_along**2
        info = np.linalg.inv(cov)
        edges.extend(
            np.array([lp.j for lp in loops]),
            np.array([lp.i for lp in loops]),
            np.array([lp.z for lp in loops]),
            info,
            pg.LOOP,
        )
    return edges


@dataclass(frozen=True)
class _Candidate:
    """A loop candidate of a round: query ``i``, earlier keyframe ``j`` on the submap
    centred on ``c``, the coarse search's ``reach`` (m) and yaw (deg), and the prior
    covariance (3, 3) of the correction the verification gates on."""

    i: int
    j: int
    c: int
    reach: float
    yaw_deg: float
    prior_cov: np.ndarray


def _detect(
    x: np.ndarray,
    points: Sequence[np.ndarray],
    dist: np.ndarray,
    to_anchor: np.ndarray,
    queries: np.ndarray,
    submaps: Submaps,
    tested: set[tuple[int, int]],
    stats: LoopStats,
    p: BackendParams,
) -> list[Loop]:
    """One round of candidates, matching and per-match verification: the candidates in
    query order, matched on ``p.threads`` threads, verified in that order (the same loops
    and counts whatever the threads)."""
    plan = _candidates(x, points, dist, to_anchor, queries, submaps, tested, stats, p)
    runs = submap_runs([cand.c for cand in plan], p.threads)
    if len(runs) > 1:
        with ThreadPoolExecutor(len(runs)) as pool:
            parts = list(
                pool.map(lambda run: _matches(plan, run, x, points, dist, submaps, p), runs)
            )
    else:
        parts = [_matches(plan, run, x, points, dist, submaps, p) for run in runs]
    matches: list[Match | None] = [None] * len(plan)
    for run, part in zip(runs, parts, strict=True):
        for n, m in zip(run.tolist(), part, strict=True):
            matches[n] = m
    loop_cov_j = np.diag(
        [p.loop_sigma_xy**2, p.loop_sigma_xy**2, math.radians(p.loop_sigma_yaw_deg) ** 2]
    )
    new: list[Loop] = []
    for cand, m in zip(plan, matches, strict=True):
        if m is None:
            continue
        stats.matched += 1
        why = verify_match(m, x[cand.i], cand.prior_cov, p)
        if why is not None:
            setattr(stats, why, getattr(stats, why) + 1)
            continue
        z = se2.between(x[cand.j], m.pose)
        if along_only(m, p):
            cov = loop_cov_j.copy()
            _free_along(cov, along_axis(z), p.loop_along_sigma)
            new.append(Loop(cand.j, cand.i, z, cov, True))
        else:
            new.append(Loop(cand.j, cand.i, z, loop_cov_j))
    return new


def _candidates(
    x: np.ndarray,
    points: Sequence[np.ndarray],
    dist: np.ndarray,
    to_anchor: np.ndarray,
    queries: np.ndarray,
    submaps: Submaps,
    tested: set[tuple[int, int]],
    stats: LoopStats,
    p: BackendParams,
) -> list[_Candidate]:
    """The round's candidates not tested before, in query order (counted in ``stats``)."""
    plan: list[_Candidate] = []
    for i in queries.tolist():
        if points[i].shape[0] < p.min_points:
            continue
        stats.queries += 1
        # relative uncertainty to every earlier keyframe: along the path, or through
        # the nearest closed loop when that is shorter
        travel = np.minimum(dist[i] - dist, to_anchor[i] + to_anchor)
        s_pos, s_yaw = chain_sigma(travel, p)
        reach = np.clip(p.gate_sigmas * s_pos, p.min_search_xy, p.search_xy)
        for j in loop_candidates(x, i, dist, reach, p):
            c = submaps.centre(j)
            if (i, c) in tested:
                continue
            tested.add((i, c))
            stats.candidates += 1
            yaw_gate = math.degrees(p.gate_sigmas * float(s_yaw[j]))
            yaw = min(p.search_yaw_deg, max(2.0, yaw_gate))
            prior = chain_cov(np.array(travel[j]), p)
            plan.append(_Candidate(i, j, c, float(reach[j]), yaw, prior))
    return plan


def submap_runs(centres: Sequence[int], threads: int) -> list[np.ndarray]:
    """The candidates' indices split into at most ``threads`` runs, each submap's
    candidates together in one run (in their order) so that each submap's fields are built
    once: the submaps in order of first use, each to the run with the fewest candidates so
    far (the lowest on ties). Each match depends on its candidate alone, so the split
    changes the time, never a result."""
    groups: dict[int, list[int]] = {}
    for n, c in enumerate(centres):
        groups.setdefault(c, []).append(n)
    runs: list[list[int]] = [[] for _ in range(max(1, min(threads, len(groups))))]
    for members in groups.values():
        min(runs, key=len).extend(members)
    return [np.array(r, dtype=np.int64) for r in runs if r] or [np.zeros(0, np.int64)]


def _matches(
    plan: Sequence[_Candidate],
    run: np.ndarray,
    x: np.ndarray,
    points: Sequence[np.ndarray],
    dist: np.ndarray,
    submaps: Submaps,
    p: BackendParams,
) -> list[Match | None]:
    """The matches of the candidates ``plan[run]`` (``submap_runs``: each submap's
    candidates one after the other, its fields kept in a cache of the run's own); ``None``
    where the submap or the query cloud is too small."""
    mine = Submaps(submaps.scans, submaps.dist, p, submaps.keep)
    fine_search = Search(
        p.fine_resolution, p.fine_sigma, p.fine_search, p.fine_search_yaw_deg, p.fine_yaw_step_deg
    )
    placed = PlacedScans(x, points)  # the query clouds overlap: each scan placed once
    clouds: dict[int, np.ndarray] = {}
    out: list[Match | None] = []
    for cand in (plan[k] for k in run.tolist()):
        fields = mine.fields(cand.c)
        if cand.i not in clouds:
            clouds[cand.i] = _query_cloud(placed, dist, cand.i, p)
        cloud = clouds[cand.i]
        if fields is None or cloud.shape[0] < p.min_points:
            out.append(None)
            continue
        coarse_search = Search(
            p.coarse_resolution, p.coarse_sigma, cand.reach, cand.yaw_deg, p.coarse_yaw_step_deg
        )
        out.append(
            match(
                fields[0],
                fields[1],
                coarse_search,
                fine_search,
                x[cand.i],
                cloud,
                p.exclusion,
                math.radians(p.exclusion_yaw_deg),
                p.max_second,
                fields[2],
            )
        )
    return out
