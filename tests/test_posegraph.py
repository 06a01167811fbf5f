"""The pose-graph back end: the GTSAM solver, keyframes and thinning, matching, loop
verification on look-alike streets, and a revisit drive it corrects."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from shared_paths import CARMEN

from slam_core import lidar_scale as ls
from slam_core import match_pruned as mp
from slam_core import posegraph as pg
from slam_core import posegraph_bias as pb
from slam_core import posegraph_loops as pl
from slam_core import posegraph_match as pm
from slam_core import posegraph_odometry as po
from slam_core import se2
from slam_core.metrics import align_se2


# --- scenes -----------------------------------------------------------------------------
def _lattice(period: float = 30.0, block: float = 20.0, n: int = 5) -> np.ndarray:
    """(M, 4) wall segments [x0, y0, x1, y1] of an n x n lattice of identical square
    blocks: every intersection looks like every other."""
    segs = []
    for bx in range(-1, n):
        for by in range(-1, n):
            x0, y0 = bx * period, by * period
            x1, y1 = x0 + block, y0 + block
            segs += [(x0, y0, x1, y0), (x1, y0, x1, y1), (x1, y1, x0, y1), (x0, y1, x0, y0)]
    return np.array(segs, dtype=np.float64)


def _scan(
    pose: np.ndarray, walls: np.ndarray, n_beams: int = 360, reach: float = 30.0
) -> np.ndarray:
    """(P, 2) vehicle-frame points of a level 2D scan from ``pose`` (first hit per beam)."""
    a = np.linspace(-np.pi, np.pi, n_beams, endpoint=False)
    d = np.stack([np.cos(pose[2] + a), np.sin(pose[2] + a)], 1)  # (B, 2)
    p0, e = walls[:, :2], walls[:, 2:] - walls[:, :2]  # (M, 2)
    rel = p0 - pose[:2]
    den = d[:, None, 0] * -e[None, :, 1] - d[:, None, 1] * -e[None, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (rel[None, :, 0] * -e[None, :, 1] - rel[None, :, 1] * -e[None, :, 0]) / den
        u = (d[:, None, 0] * rel[None, :, 1] - d[:, None, 1] * rel[None, :, 0]) / den
    hit = (np.abs(den) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
    t = np.where(hit, t, np.inf).min(axis=1)
    ok = t <= reach
    return np.stack([t[ok] * np.cos(a[ok]), t[ok] * np.sin(a[ok])], 1)


def _route(waypoints: list[tuple[float, float]], step: float = 1.0) -> np.ndarray:
    """(N, 3) poses every ``step`` m along straight legs between waypoints."""
    out = []
    for (x0, y0), (x1, y1) in zip(waypoints[:-1], waypoints[1:], strict=True):
        length = math.hypot(x1 - x0, y1 - y0)
        yaw = math.atan2(y1 - y0, x1 - x0)
        for s in np.arange(0.0, length, step):
            out.append((x0 + s * math.cos(yaw), y0 + s * math.sin(yaw), yaw))
    return np.array(out)


def _drifted(poses: np.ndarray, yaw_per_m: float) -> np.ndarray:
    """The same steps with a heading bias of ``yaw_per_m`` rad per metre added."""
    steps = se2.between(poses[:-1], poses[1:])
    out = [poses[0]]
    for z in steps:
        bias = yaw_per_m * math.hypot(z[0], z[1])
        out.append(se2.compose(out[-1], z + np.array([0.0, 0.0, bias])))
    return np.array(out)


def _rmse(x: np.ndarray, ref: np.ndarray) -> float:
    rot, t = align_se2(x[:, :2], ref[:, :2])
    return float(np.sqrt(((x[:, :2] @ rot.T + t - ref[:, :2]) ** 2).sum(axis=1).mean()))


# --- the solver -------------------------------------------------------------------------
def _square(n_side: int = 10, step: float = 1.0) -> np.ndarray:
    """Poses around a square loop, ``n_side`` steps per side, ending at the start."""
    poses = [np.zeros(3)]
    for _ in range(4):
        for q in range(n_side):
            inc = np.array([step, 0.0, np.pi / 2 if q == n_side - 1 else 0.0])
            poses.append(se2.compose(poses[-1], inc))
    return np.array(poses)


def _chain(poses: np.ndarray, sigma_xy: float = 0.05, sigma_yaw: float = 0.01) -> pg.Edges:
    edges = pg.Edges()
    n = poses.shape[0]
    z = se2.between(poses[:-1], poses[1:])
    edges.extend(
        np.arange(n - 1), np.arange(1, n), z, pg.information(sigma_xy, sigma_yaw), pg.SEQUENTIAL
    )
    return edges


def test_solver_recovers_the_known_answer_from_a_noisy_start() -> None:
    truth = _square()
    edges = _chain(truth)
    edges.add(0, truth.shape[0] - 1, se2.between(truth[0], truth[-1]), np.eye(3) * 400, pg.LOOP)
    start = truth + np.random.default_rng(0).normal(scale=[0.3, 0.3, 0.05], size=truth.shape)
    start[0] = truth[0]
    out = pg.solve(start, edges)
    np.testing.assert_allclose(out[:, :2], truth[:, :2], atol=1e-5)
    np.testing.assert_allclose(se2.wrap(out[:, 2] - truth[:, 2]), 0.0, atol=1e-6)
    assert np.array_equal(out, pg.solve(start, edges))  # deterministic


def test_loop_closes_drift_and_false_loop_is_switched_off() -> None:
    truth = _square()
    drifted = _drifted(truth, 0.01)
    edges = _chain(drifted)
    n = truth.shape[0]
    for a, b in ((0, n - 1), (1, n - 2), (0, n - 2)):
        edges.add(a, b, se2.between(truth[a], truth[b]), pg.information(0.05, 0.01), pg.LOOP)
    edges.add(5, 20, np.array([1.0, 0.0, 0.0]), pg.information(0.05, 0.01), pg.LOOP)  # false
    out = drifted
    for phi in (1e4, 1e3, 1e2, 5.0):
        out = pg.solve(out, edges, phi)
    before = np.linalg.norm(drifted[:, :2] - truth[:, :2], axis=1).max()
    after = np.linalg.norm(out[:, :2] - truth[:, :2], axis=1).max()
    assert before > 1.0 and after < 0.1 * before
    assert pg.edge_weights(out, edges, 5.0)[-1] < 0.01
    # one set of factors for the whole annealing: the bits of a solve per parameter, with
    # a plain edge after the loops too (the factors keep the edges' order)
    edges.add(3, 4, se2.between(drifted[3], drifted[4]), pg.information(0.05, 0.01), pg.ODOMETRY)
    step_by_step = drifted
    for phi in (1e4, 1e3, 1e2, 5.0):
        step_by_step = pg.solve(step_by_step, edges, phi)
    annealed = pg.solve_annealed(drifted, edges, (1e4, 1e3, 1e2, 5.0))
    assert annealed.tobytes() == step_by_step.tobytes()
    assert not np.array_equal(annealed, out)  # the extra edge moved it: the test can fail


# --- keyframes --------------------------------------------------------------------------
def test_keyframes_thin_instead_of_refusing_and_carry_follows() -> None:
    poses = _route([(0, 0), (400, 0), (400, 300)], step=0.1)  # 7000 poses, 700 m
    t_ns = np.arange(poses.shape[0], dtype=np.int64) * 10_000_000
    p = pl.BackendParams(max_nodes=200)
    key, distance = pl.thinned_keyframes(poses, t_ns, p)
    assert key.shape[0] <= 200 and distance > p.keyframe_distance
    assert key[0] == 0 and key[-1] == poses.shape[0] - 1
    full, d_full = pl.thinned_keyframes(poses, t_ns, pl.BackendParams())
    assert d_full == 1.0 and 700 <= full.shape[0] <= 705
    shifted = poses[key] + np.array([1.0, 2.0, 0.0])
    np.testing.assert_allclose(pl.carry(poses, key, shifted), poses + [1.0, 2.0, 0.0], atol=1e-9)


# --- matching and verification ----------------------------------------------------------
def _matched(
    walls: np.ndarray, map_poses: np.ndarray, truth: np.ndarray, guess: np.ndarray, xy: float
) -> pm.Match:
    """The match of a scan from ``truth``, started at ``guess`` and searched +-``xy`` m,
    against a map of the scans from ``map_poses``."""
    scans = pm.KeyframeScans(map_poses, [_scan(q, walls) for q in map_poses], np.zeros(2))
    coarse = pm.field_of(pm.build_grid(scans, 0.4), 0.6, 30)
    fine = pm.field_of(pm.build_grid(scans, 0.2), 0.4, 10)
    return pm.match(
        coarse,
        fine,
        pm.Search(0.4, 0.6, xy, 6.0, 1.0),
        pm.Search(0.2, 0.4, 0.6, 1.5, 0.25),
        guess,
        _scan(truth, walls),
        2.0,
        np.deg2rad(4.0),
    )


def test_match_recovers_an_offset_on_the_lattice() -> None:
    p = pl.BackendParams()
    truth = np.array([30.0, 26.0, 0.3])
    guess = truth + np.array([1.5, -1.0, np.deg2rad(3.0)])
    m = _matched(_lattice(), _route([(25.0, 25.0), (45.0, 25.0)]), truth, guess, 3.0)
    assert np.hypot(*(m.pose[:2] - truth[:2])) < 0.15  # 1.8 m and 3 deg off at the start
    assert abs(se2.wrap(m.pose[2] - truth[2])) < np.deg2rad(0.5)
    assert pl.verify_match(m, guess, np.diag([4.0, 4.0, 0.01]), p) is None


def _street_match(walls: np.ndarray, truth: np.ndarray, guess: np.ndarray) -> pm.Match:
    """``_matched`` against scans taken every metre along the x axis over 100 m."""
    return _matched(walls, _route([(0.0, 0.0), (100.0, 0.0)]), truth, guess, 5.0)


def test_a_street_of_uniform_facades_is_ambiguous_along_it_only() -> None:
    """Two blank facades 16 m apart: a match there is as good anywhere along the street
    (rejected as ambiguous by default) but not across it or in heading, so with
    ``loop_along_sigma`` it is kept, with the along-track offset left free in the
    verification. Facades every 4 m across (a second peak across the road) stay
    ambiguous either way."""
    street = np.array([[-60.0, -8.0, 260.0, -8.0], [-60.0, 8.0, 260.0, 8.0]])
    truth = np.array([50.0, 1.0, 0.02])
    guess = truth + np.array([1.6, -0.8, np.deg2rad(2.0)])
    m = _street_match(street, truth, guess)
    assert m.second > 0.95  # along the street
    assert m.second_across < pl.BackendParams().max_second
    assert abs(m.pose[1] - truth[1]) < 0.15  # across the road
    assert abs(se2.wrap(m.pose[2] - truth[2])) < np.deg2rad(0.5)
    prior = np.diag([4.0, 4.0, 0.01])
    p = pl.BackendParams()
    assert pl.verify_match(m, guess, prior, p) == "ambiguous"
    kept = dataclasses.replace(p, loop_along_sigma=10.0)
    assert pl.along_only(m, kept) and not pl.along_only(m, p)
    assert pl.verify_match(m, guess, prior, kept) is None
    # a tight prior: the free along-track offset still passes, an offset across does not
    tight = np.diag([0.01, 0.01, 1e-4])
    along_guess = np.array([m.pose[0] + 3.0, m.pose[1], m.pose[2]])
    assert pl.verify_match(m, along_guess, tight, kept) is None
    across_guess = np.array([m.pose[0], m.pose[1] + 1.5, m.pose[2]])
    assert pl.verify_match(m, across_guess, tight, kept) == "mahalanobis"
    rows = np.array([[-60.0, y, 260.0, y] for y in np.arange(-10.0, 10.1, 4.0)])
    m = _street_match(rows, truth, guess)
    assert m.second_across > 0.8
    assert not pl.along_only(m, kept)
    assert pl.verify_match(m, guess, prior, kept) == "ambiguous"


def test_an_along_only_loop_holds_the_graph_across_the_street_only() -> None:
    """With the good-gyro settings, a loop between opposite passes of a street running at
    30 deg in the earlier keyframe's frame: its information along that street is nil, its
    yaw's is that of 3 deg, and across the street it keeps the loop's 0.2 m."""
    p = dataclasses.replace(pl.BackendParams(), **pl.GOOD_GYRO)  # type: ignore[arg-type]
    a = math.radians(30.0)
    z = np.array([5.0 * math.cos(a), 5.0 * math.sin(a), math.pi + 2 * a])
    assert pl.along_axis(z) == pytest.approx(a)
    u, n = np.array([math.cos(a), math.sin(a)]), np.array([-math.sin(a), math.cos(a)])
    cov = np.diag([0.2**2, 0.2**2, math.radians(0.5) ** 2])
    cov[:2, :2] += p.loop_along_sigma**2 * np.outer(u, u)
    edges = pl.with_loops(pg.Edges(), [pl.Loop(0, 1, z, cov, along_only=True)], p)
    info = edges.info[0]
    assert u @ info[:2, :2] @ u < 1e-5
    assert n @ info[:2, :2] @ n == pytest.approx(1 / 0.2**2, rel=1e-3)
    assert info[2, 2] == pytest.approx(1 / math.radians(3.0) ** 2, rel=1e-6)
    plain = pl.with_loops(pg.Edges(), [pl.Loop(0, 1, z, np.diag([0.04, 0.04, 1e-4]))], p)
    assert plain.info[0, 2, 2] == pytest.approx(1 / math.radians(1.0) ** 2, rel=1e-6)


def test_pcm_keeps_the_consistent_loops_and_drops_a_look_alike_group() -> None:
    """Loops of a revisit, plus a smaller group that claims the look-alike intersection one
    block (30 m) along: each group is self-consistent, only the larger one survives; and
    a lone loop without a consistent neighbour is not trusted."""
    truth = _route([(25, 25), (115, 25), (115, 85), (25, 85), (25, 25), (85, 25)])
    p = pl.BackendParams()
    dist = pl.travelled(truth)
    cov = np.diag([0.04, 0.04, 1e-4])
    true_pairs = [(j, j + 300) for j in range(2, 40, 4)]  # the revisit of the first street
    loops = [pl.Loop(j, i, se2.between(truth[j], truth[i]), cov) for j, i in true_pairs]
    shift = np.array([30.0, 0.0, 0.0])  # the claimed match is the next intersection east
    false = [pl.Loop(j, i, se2.between(truth[j] + shift, truth[i]), cov) for j, i in true_pairs[:4]]
    lone = pl.Loop(60, 200, se2.between(truth[60], truth[200]) + np.array([0.0, 5.0, 0.0]), cov)
    keep = pl.consistent_set([*loops, *false, lone], truth, dist, p)
    assert keep[: len(loops)].all()
    assert not keep[len(loops) :].any()


def _lattice_drive() -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Truth, drifted front-end poses and scans of a drive round two blocks of the
    lattice and back along its first street (a revisit through look-alike intersections)."""
    walls = _lattice()
    truth = _route([(25, 25), (115, 25), (115, 85), (25, 85), (25, 25), (85, 25)])
    drifted = _drifted(truth, np.deg2rad(0.01))
    return truth, drifted, [_scan(q, walls) for q in truth]


def test_revisit_drive_is_corrected_and_no_false_loop_is_kept() -> None:
    truth, drifted, points = _lattice_drive()
    p = pl.BackendParams()
    result = pl.optimise_keyframes(pm.KeyframeScans(drifted, points, np.zeros(2)), p)
    # every kept loop is the true relative pose, none one block off
    assert result.stats.accepted >= 5
    for lp in result.loops:
        err = se2.between(se2.between(truth[lp.j], truth[lp.i]), lp.z)
        assert np.hypot(err[0], err[1]) < 0.5, lp
    before, after = _rmse(drifted, truth), _rmse(result.poses, truth)
    assert before > 0.5  # the drift the front end leaves: 2.8 m off on its return
    assert after < 0.1 and after < 0.1 * before
    # candidates matched on one thread or three: the same loops, counts and poses
    for threads in (1, 3):
        other = pl.optimise_keyframes(
            pm.KeyframeScans(drifted, points, np.zeros(2)), dataclasses.replace(p, threads=threads)
        )
        assert other.stats == result.stats and other.poses.tobytes() == result.poses.tobytes()
        assert [(lp.j, lp.i, lp.z.tobytes()) for lp in other.loops] == [
            (lp.j, lp.i, lp.z.tobytes()) for lp in result.loops
        ]


def test_uncertainty_spanning_two_look_alike_intersections_closes_no_loop() -> None:
    """When the pose uncertainty is as large as the blocks, the search window holds two
    or more identical intersections: every match is ambiguous and none is closed."""
    truth, drifted, points = _lattice_drive()
    wide = dataclasses.replace(
        pl.BackendParams.for_resolution(0.5),
        chain_q_xy=4.0,  # 3 sigma > 30 m after 20 m of path
        search_xy=36.0,
        submap_half=40.0,  # the scans reach 30 m: a submap over the whole window
    )
    result = pl.optimise_keyframes(pm.KeyframeScans(drifted, points, np.zeros(2)), wide)
    assert result.stats.matched > 0
    assert result.stats.accepted == 0
    assert result.stats.ambiguous == result.stats.matched
    np.testing.assert_array_equal(result.poses, drifted)


@pytest.mark.skipif(
    not (CARMEN / "aces-corrected.log.gz").exists(), reason="CARMEN logs not present"
)
def test_aces_backend_improves_a_drifted_trajectory() -> None:
    """Real ACES scans: the reference trajectory with a heading drift added, corrected by
    the back end (without running the particle filter, to stay fast)."""
    from slam_core.io.carmen import read_carmen

    log = read_carmen(CARMEN / "aces-corrected.log.gz")
    n = 280
    ref = log.reference.poses[:n]
    a = np.asarray(log.beam_angles, dtype=np.float64)
    dirs = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)
    tr = np.array([log.laser_offset_x, 0.0, 0.3])
    points = pm.scan_points(log.ranges[:n], dirs, tr, 0.1, 40.0)
    drifted = _drifted(ref, np.deg2rad(0.05))
    p = pl.BackendParams.for_resolution(0.05, rounds=2)
    result = pl.optimise_keyframes(pm.KeyframeScans(drifted, points, tr[:2]), p, odometry=drifted)
    assert result.stats.accepted > 0
    assert _rmse(result.poses, ref) < 0.5 * _rmse(drifted, ref)


# --- the calibrated odometry (a car with a good gyro) -----------------------------------
def _odometry_of(truth: np.ndarray, scale: float, bias: float, dt: float) -> np.ndarray:
    """Dead reckoning of ``truth`` (N, 3) with every distance times ``scale`` and a gyro
    bias of ``bias`` rad/s over steps of ``dt`` s."""
    steps = se2.between(truth[:-1], truth[1:])
    out = [truth[0]]
    for z in steps:
        out.append(se2.compose(out[-1], np.array([scale * z[0], scale * z[1], z[2] + bias * dt])))
    return np.array(out)


def _jittered(truth: np.ndarray, sigma_xy: float, sigma_yaw: float, seed: int) -> np.ndarray:
    """A filter's estimate: the truth with independent pose noise (its map holds it)."""
    rng = np.random.default_rng(seed)
    noise = rng.normal(size=truth.shape) * np.array([sigma_xy, sigma_xy, sigma_yaw])
    return truth + noise


def test_odometry_calibration_recovers_wheel_scale_and_gyro_bias() -> None:
    truth = _route([(0, 0), (200, 0), (200, 150), (0, 150), (0, 0), (120, 0)], step=1.0)
    dt = 0.2  # 5 m/s, 164 s
    t_s = np.arange(truth.shape[0]) * dt
    bias = np.deg2rad(15.0) / 3600.0
    odometry = _odometry_of(truth, 1.008, bias, dt)
    estimate = _jittered(truth, 0.1, np.deg2rad(0.2), seed=1)
    scale, fitted = po.odometry_calibration(odometry, estimate, t_s, 20.0)
    assert abs(scale * 1.008 - 1.0) < 3e-4
    # the slope's standard error here is 3.5 % of the bias
    assert abs(fitted - bias) < 0.15 * bias
    calibrated = po.calibrated_odometry(odometry, t_s, scale, fitted)
    # the calibrated odometry is far closer to the truth than dead reckoning or the filter
    assert _rmse(odometry, truth) > 0.5
    assert _rmse(calibrated, truth) < 0.05 < _rmse(estimate, truth)
    np.testing.assert_allclose(po.calibrated_odometry(odometry, t_s, 1.0, 0.0), odometry, atol=1e-9)


def test_revisit_drive_with_the_calibrated_odometry_chain() -> None:
    """The good-gyro graph: the odometry (0.6 % long, a 15 deg/h gyro bias) calibrated to
    a jittery filter estimate and chained tightly, loops through the look-alike lattice;
    no false loop, and the result is closer to the truth than the filter's poses."""
    walls = _lattice()
    truth = _route([(25, 25), (115, 25), (115, 85), (25, 85), (25, 25), (85, 25)])
    dt = 0.1
    t_s = np.arange(truth.shape[0]) * dt
    odometry = _odometry_of(truth, 1.006, np.deg2rad(15.0) / 3600.0, dt)
    estimate = _jittered(truth, 0.05, np.deg2rad(0.2), seed=2)
    points = [_scan(q, walls) for q in truth]
    p = dataclasses.replace(pl.BackendParams(), **pl.GOOD_GYRO)  # type: ignore[arg-type]
    result = pl.optimise_keyframes(
        pm.KeyframeScans(estimate, points, np.zeros(2)), p, odometry, t_s
    )
    assert result.calibration is not None
    assert result.stats.accepted >= 5
    for lp in result.loops:
        err = se2.between(se2.between(truth[lp.j], truth[lp.i]), lp.z)
        assert np.hypot(err[0], err[1]) < 0.5, lp
    assert _rmse(result.poses, truth) < 0.25 * _rmse(estimate, truth)
    # the graph keeps the first pose (where the odometry starts), not the filter's frame
    np.testing.assert_allclose(result.poses[0], estimate[0], atol=1e-2)


def test_odometry_calibrated_to_the_loop_closed_graph_not_to_a_drifting_filter() -> None:
    """A laser log's odometry (2 % long, a 0.002 rad/s gyro bias) and a filter whose
    heading drifts (0.01 deg/m: 2.8 m off on its return): fitted to the filter the gyro
    bias is off by the filter's drift; ``recalibrate`` fits it to the loop-closed
    keyframes instead, and the graph solved again on that odometry holds its heading twice
    as well (the scale only to 1 %: the lattice's streets have nothing along them, so the
    first solve took its distances from the uncalibrated odometry)."""
    truth, drifted, points = _lattice_drive()
    dt = 0.5
    t_s = np.arange(truth.shape[0]) * dt
    bias = 0.002
    odometry = _odometry_of(truth, 1.02, bias, dt)
    _, from_filter = po.odometry_calibration(odometry, drifted, t_s, 20.0)
    assert abs(from_filter - bias) > 0.1 * bias
    plain = pl.BackendParams()
    recal = dataclasses.replace(plain, recalibrate=True)
    scans = pm.KeyframeScans(drifted, points, np.zeros(2))
    before = pl.optimise_keyframes(scans, plain, odometry, t_s)
    after = pl.optimise_keyframes(scans, recal, odometry, t_s)
    assert before.calibration is None and after.calibration is not None
    scale, fitted = after.calibration
    assert abs(scale * 1.02 - 1.0) < 1e-2
    assert abs(fitted - bias) < 0.02 * bias
    assert _yaw_rms(after.poses, truth) < 0.6 * _yaw_rms(before.poses, truth)
    assert _rmse(after.poses, truth) <= _rmse(before.poses, truth)


def _yaw_rms(x: np.ndarray, ref: np.ndarray) -> float:
    """RMS heading error (rad) after removing the mean (the alignment's rotation)."""
    e = se2.wrap(x[:, 2] - ref[:, 2])
    return float(np.sqrt(np.mean((e - e.mean()) ** 2)))


# --- the lidar's measurement of the odometry's scale ------------------------------------
def _noisy_scans(poses: np.ndarray, walls: np.ndarray, seed: int) -> list[np.ndarray]:
    """Scans from ``poses`` with 2 cm of range noise."""
    rng = np.random.default_rng(seed)
    out = []
    for q in poses:
        pts = _scan(q, walls)
        r = np.hypot(pts[:, 0], pts[:, 1])
        out.append(pts * ((r + rng.normal(0.0, 0.02, r.shape)) / r)[:, None])
    return out


def test_registration_measures_the_chord_where_surfaces_face_along_the_path() -> None:
    walls = _lattice()
    p = ls.LidarScaleParams()
    a, b = np.array([5.0, 25.0, 0.0]), np.array([15.0, 25.2, 0.01])  # an intersection ahead
    true = se2.between(a, b)
    guess = true + np.array([0.3, -0.1, 0.005])  # 3 % of the chord off, as bad wheels
    src, dst = _scan(b, walls), _scan(a, walls)
    got = ls.register(src, dst, guess, p)
    assert got is not None
    z, h = got
    np.testing.assert_allclose(z, true, atol=5e-3)
    # a featureless street: two parallel walls 200 m long, nothing across them
    street = np.array([[-100.0, -8.0, 100.0, -8.0], [-100.0, 8.0, 100.0, 8.0]])
    a, b = np.zeros(3), np.array([10.0, 0.0, 0.0])
    along = np.array([1.0, 0.0])
    src, dst = _scan(b, street), _scan(a, street)
    assert ls.register(src, dst, se2.between(a, b), p, along) is None
    got = ls.register(src, dst, se2.between(a, b), p)
    assert got is not None
    cov = np.linalg.inv(got[1] + 1e-9 * np.eye(3))
    assert 1.0 / cov[0, 0] < p.min_information < 1.0 / cov[1, 1]


def test_robust_ratio_ignores_a_pair_that_matched_the_wrong_corner() -> None:
    rng = np.random.default_rng(3)
    odo = np.full(40, 10.0)
    along = 0.995 * odo + rng.normal(0.0, 0.005, 40)
    along[7] = 10.0 * 0.995 + 3.0  # one block off
    est = ls.robust_ratio(along, odo, np.full(40, 50.0))
    assert abs(est - 0.995) < 3e-4
    assert abs(float(along.sum() / odo.sum()) - 0.995) > 5e-3  # the plain ratio is not


def test_lidar_scale_recovers_the_wheels_scale_the_filter_followed() -> None:
    """The odometry 0.6 % long and the filter's path with it (a street it could not see
    along): fitted to the filter the scale stays wrong; the lidar's chords measure it."""
    walls = _lattice()
    truth = _route([(25, 25), (115, 25), (115, 85), (25, 85), (25, 25), (85, 25)])
    dt = 0.1
    t_s = np.arange(truth.shape[0]) * dt
    bias = np.deg2rad(10.0) / 3600.0
    odometry = _odometry_of(truth, 1.006, bias, dt)
    points = _noisy_scans(truth, walls, seed=4)
    follower = _odometry_of(truth, 1.006, 0.0, dt)  # the filter: heading held, scale not
    fitted, fitted_bias = po.odometry_calibration(odometry, follower, t_s, 20.0)
    assert abs(fitted * 1.006 - 1.0) > 5e-3
    got = ls.lidar_scale(odometry, t_s, fitted_bias, points, ls.LidarScaleParams())
    assert got.scale is not None and got.informative >= 10
    assert abs(got.scale * 1.006 - 1.0) < 5e-4
    # the chain it calibrates is far closer to the truth than the one the filter gives
    with_lidar = po.calibrated_odometry(odometry, t_s, got.scale, fitted_bias)
    with_filter = po.calibrated_odometry(odometry, t_s, fitted, fitted_bias)
    assert _rmse(with_lidar, truth) < 0.2 * _rmse(with_filter, truth)


def test_shared_clouds_register_each_pair_as_clouds_of_its_own_do() -> None:
    """A keyframe's cloud, tree and normals, shared by its pairs and kept from the
    screening for the first full round, give every pair the bits that clouds built for it
    alone give."""
    walls = _lattice()
    truth = _route([(25, 25), (115, 25), (115, 85)])
    points = _noisy_scans(truth, walls, seed=6)
    p = ls.LidarScaleParams()
    dist = po.travelled(truth)
    pairs = ls.chord_pairs(dist, p).tolist()
    clouds = ls._Clouds(pm.PlacedScans(truth, points), dist, p)
    compared = 0
    for screen in (True, False):
        for k, m in pairs:
            z_odo = se2.between(truth[k], truth[m])
            u = z_odo[:2] / np.hypot(z_odo[0], z_odo[1])
            alone_scans = pm.PlacedScans(truth, points)
            dst = ls.cloud_around(alone_scans, dist, k, p)
            src = ls.cloud_around(alone_scans, dist, m, p)
            alone = (
                None if dst is None or src is None else ls.register(src, dst, z_odo, p, u, screen)
            )
            a, b = clouds.around(k), clouds.around(m)
            shared = None if a is None or b is None else ls._icp(b, a, z_odo, p, u, screen)
            assert (alone is None) == (shared is None), (k, m, screen)
            if alone is not None and shared is not None:
                assert alone[0].tobytes() == shared[0].tobytes()
                assert alone[1].tobytes() == shared[1].tobytes()
                compared += 1
        clouds.keep(np.array(pairs[:3]).ravel())  # the rest are built again
    assert compared >= 20


def test_lidar_scale_declines_without_enough_pairs_that_see_along_the_path() -> None:
    street = np.array([[-500.0, -8.0, 500.0, -8.0], [-500.0, 8.0, 500.0, 8.0]])
    truth = _route([(-200, 0), (200, 0)])
    t_s = np.arange(truth.shape[0]) * 0.1
    odometry = _odometry_of(truth, 1.006, 0.0, 0.1)
    got = ls.lidar_scale(odometry, t_s, 0.0, _noisy_scans(truth, street, 5), ls.LidarScaleParams())
    assert got.scale is None and got.pairs > 50 and got.informative < 10


# --- the gyro bias checked against the loops --------------------------------------------
DEG_H = math.radians(1.0) / 3600.0


def _gyro_odometry(
    truth: np.ndarray, bias: float, noise: float, dt: float, seed: int
) -> np.ndarray:
    """Dead reckoning of ``truth`` with a gyro bias (rad/s) and angle random walk ``noise``
    (rad/sqrt(s)) over steps of ``dt`` s."""
    rng = np.random.default_rng(seed)
    steps = se2.between(truth[:-1], truth[1:])
    steps[:, 2] += bias * dt + rng.normal(0.0, noise * math.sqrt(dt), steps.shape[0])
    out = [truth[0]]
    for z in steps:
        out.append(se2.compose(out[-1], z))
    return np.array(out)


def _laps() -> tuple[np.ndarray, pg.Edges]:
    """Three laps of a 200 x 120 m block at 10 m/s, 1 m steps, and exact loops (0.2 m,
    0.5 deg) from every 10th pose of laps 2 and 3 to lap 1."""
    lap = _route([(0, 0), (200, 0), (200, 120), (0, 120), (0, 0)])
    truth = np.concatenate([lap, lap, lap])
    n = lap.shape[0]
    loops = pg.Edges()
    j = np.arange(0, n, 10)
    for i in (j + n, j + 2 * n):
        z = se2.between(truth[j], truth[i])
        loops.extend(j, i, z, pg.information(0.2, math.radians(0.5)), pg.LOOP)
    return truth, loops


def _odometry_chain(odo: np.ndarray) -> pg.Edges:
    z = se2.between(odo[:-1], odo[1:])
    n = odo.shape[0]
    sxy = 0.003 + 0.005 * np.hypot(z[:, 0], z[:, 1])
    syaw = np.full(n - 1, math.radians(0.01))
    edges = pg.Edges()
    edges.extend(
        np.arange(n - 1), np.arange(1, n), z, pg.informations(sxy**2, syaw**2), pg.ODOMETRY
    )
    return edges


@pytest.mark.parametrize("fit_error_deg_h", [0.5, -40.0, 60.0])
def test_bias_check_replaces_a_fit_the_loops_reject_and_keeps_a_good_one(
    fit_error_deg_h: float,
) -> None:
    truth, loops = _laps()
    dt, noise, bias = 0.1, 6e-5, 9.0 * DEG_H
    t_s = np.arange(truth.shape[0]) * dt
    odometry = _gyro_odometry(truth, bias, noise, dt, seed=3)
    fitted = bias + fit_error_deg_h * DEG_H
    # the loop-closed graph on the back end's chain at the fitted bias
    start = po.calibrated_odometry(odometry, t_s, 1.0, fitted)
    edges = _odometry_chain(start)
    edges.extend(loops.i, loops.j, loops.z, loops.info, pg.LOOP)
    for phi in (1e4, 1e3, 1e2, 5.0):
        start = pg.solve(start, edges, phi)
    check = pb.check_bias(
        odometry, t_s, 1.0, fitted, _odometry_chain, loops, start, noise, 5.0,
        pb.BiasCheckParams(),
    )  # fmt: skip
    if abs(fit_error_deg_h) < 1.0:
        assert not check.replaced
        assert check.bias == fitted
    else:
        assert check.replaced, check
        assert abs(check.bias - bias) < 2.0 * DEG_H, check.bias / DEG_H
        assert check.cost_difference > pb.CHI2_1DOF_999


def test_still_heading_noise_measures_the_gyro_random_walk_at_stops() -> None:
    rng = np.random.default_rng(5)
    dt, noise, bias = 0.01, 6e-5, 9.0 * DEG_H
    t_ns = (np.arange(20000) * dt * 1e9).astype(np.int64)  # 200 s
    moving = (t_ns > 50e9) & (t_ns < 150e9)  # stands still 50 s at each end
    yaw = np.cumsum(bias * dt + rng.normal(0.0, noise * math.sqrt(dt), t_ns.shape[0]))
    x = np.cumsum(np.where(moving, 10.0 * dt, 0.0))
    poses = np.column_stack([x, np.zeros_like(x), yaw])
    got = pb.still_heading_noise(t_ns, poses, 10)
    assert got is not None and abs(got / noise - 1.0) < 0.3
    # too few still seconds: no measurement
    assert pb.still_heading_noise(t_ns[:5500], poses[:5500], 60) is None


def test_still_heading_noise_needs_no_more_still_seconds_than_the_good_gyro_profile() -> None:
    # two stops, 6 whole still seconds (as on the independent simulator's drives): the profile calls
    # the gyro good from them, so the bias check must get its noise from them too
    rng = np.random.default_rng(6)
    dt, noise = 0.01, 2e-5
    t_ns = (np.arange(12000) * dt * 1e9).astype(np.int64)  # 120 s
    still = ((t_ns > 30e9) & (t_ns < 33.5e9)) | ((t_ns > 80e9) & (t_ns < 83.5e9))
    yaw = np.cumsum(10.0 * DEG_H * dt + rng.normal(0.0, noise * math.sqrt(dt), t_ns.shape[0]))
    x = np.cumsum(np.where(still, 0.0, 10.0 * dt))
    poses = np.column_stack([x, np.zeros_like(x), yaw])
    got = pb.still_heading_noise(t_ns, poses, pb.BiasCheckParams().min_still_s)
    assert got is not None and 0.3 < got / noise < 2.0


def _annealed(
    scans: pm.KeyframeScans, odometry: np.ndarray, loops: list[pl.Loop], p: pl.BackendParams
) -> np.ndarray:
    """The odometry chain with ``loops`` solved from the odometry, DCS annealed."""
    edges = pl.with_loops(pl.sequential_edges(scans, p, odometry), loops, p)
    return pg.solve_annealed(odometry, edges, (*p.dcs_anneal, p.dcs_phi))


def test_good_gyro_graph_keeps_the_chain_heading_against_a_loop_cluster_yaw_error() -> None:
    """A lap, a second lap with one cluster of loops to the first whose yaws are 0.4-0.6
    deg off (a 2 m query cloud's yaw, as on the matrix's mixed world), then 400 m of new
    road. The calibrated gyro's chain holds the heading better than such loops: with the
    loops' yaw at 1 deg in the graph the road out stays near the truth (0.06 m, 0.4 m at
    its end); with 0.5 deg the cluster turns it (0.17 m, 1.3 m at its end)."""
    truth = _route([(0, 0), (200, 0), (200, 120), (0, 120), (0, 0), (200, 0), (200, 400)])
    lap = 640
    odometry = _gyro_odometry(truth, 0.0, 6e-5, 0.1, seed=4)  # calibrated: no bias left
    scans = pm.KeyframeScans(odometry, [np.zeros((0, 2))] * truth.shape[0], np.zeros(2))
    j = np.array([40, 44, 48])
    cov = np.diag([0.2**2, 0.2**2, math.radians(0.5) ** 2])
    loops = [
        pl.Loop(int(a), int(a) + lap, se2.between(truth[a], truth[a + lap]) + [0, 0, e], cov)
        for a, e in zip(j, np.radians([0.6, 0.5, 0.4]), strict=True)
    ]

    p = dataclasses.replace(pl.BackendParams(), **pl.GOOD_GYRO)  # type: ignore[arg-type]
    x = _annealed(scans, odometry, loops, p)
    assert _rmse(x, truth) < 0.08
    assert np.hypot(*(x[-1, :2] - truth[-1, :2])) < 0.6
    stiff_loops = _annealed(
        scans, odometry, loops, dataclasses.replace(p, loop_solve_sigma_yaw_deg=0.5)
    )
    assert _rmse(stiff_loops, truth) > 0.1


def test_opposite_pass_loops_shifted_along_the_road_do_not_stretch_the_graph() -> None:
    """A lap, the same lap driven the other way with loops to the first whose along-track
    offsets are all 0.2 m short (a beam sees the other face of a pole from the other
    direction: mixed 100 Hz s3's opposite-pass loops are 0.19 m short on average), then
    400 m of new road, on a calibrated gyro chain. With ``loop_opposite_sigma_along`` at 1
    m the chain holds the along-track and the loops the rest; without it, they pull."""
    out = [(0.0, 0.0), (200.0, 0.0), (200.0, 120.0), (0.0, 120.0), (0.0, 0.0)]
    truth = np.concatenate([_route(out), _route(out[::-1]), _route([(0.0, 0.0), (0.0, -400.0)])])
    lap = 640
    odometry = _gyro_odometry(truth, 0.0, 6e-5, 0.1, seed=4)  # calibrated: no bias left
    scans = pm.KeyframeScans(odometry, [np.zeros((0, 2))] * truth.shape[0], np.zeros(2))
    cov = np.diag([0.2**2, 0.2**2, math.radians(0.5) ** 2])
    loops = []
    for j in range(20, lap, 40):
        i = lap + int(np.argmin(np.hypot(*(truth[lap : 2 * lap, :2] - truth[j, :2]).T)))
        z = se2.between(truth[j], truth[i]) + np.array([-0.2, 0.0, 0.0])
        loops.append(pl.Loop(j, i, z, cov))
    assert all(math.cos(lp.z[2]) < 0 for lp in loops)

    p = dataclasses.replace(pl.BackendParams(), **pl.GOOD_GYRO)  # type: ignore[arg-type]
    held = _annealed(scans, odometry, loops, dataclasses.replace(p, loop_opposite_sigma_along=1.0))
    pulled = _annealed(
        scans, odometry, loops, dataclasses.replace(p, loop_opposite_sigma_along=0.0)
    )
    assert _rmse(held, truth) < 0.04  # 0.023 m (the chain alone: 0.029 m)
    assert _rmse(pulled, truth) > 0.06  # 0.080 m


def test_opposite_pass_loop_to_the_next_parked_car_disagrees_with_the_odometry() -> None:
    """Out along 1.8 km of streets and back the other way on a calibrated gyro's odometry
    (a fibre-optic gyro's angle random walk, no bias left). Opposite-pass loops at the
    true relative pose agree with it at every pair, up to 3.6 km of path apart; the same
    loops 4.5 m along the road (the next car of a parked row, as the held-out mixed s4
    drive's false pair) disagree; a same-direction loop is not this gate's to judge."""
    out = [(0.0, 0.0), (600.0, 0.0), (600.0, 600.0), (0.0, 600.0)]
    truth = np.concatenate([_route(out), _route(out[::-1])])
    n = truth.shape[0] // 2
    odometry = _gyro_odometry(truth, 0.0, 6e-5, 0.1, seed=5)
    dist = pl.travelled(truth)
    p = dataclasses.replace(pl.BackendParams(), **pl.GOOD_GYRO)  # type: ignore[arg-type]
    cov = np.diag([0.2**2, 0.2**2, math.radians(0.5) ** 2])
    along = np.array([4.5, 0.0, 0.0])
    for j in range(10, n - 10, 50):
        i = n + int(np.argmin(np.hypot(*(truth[n:, :2] - truth[j, :2]).T)))
        true = pl.Loop(j, i, se2.between(truth[j], truth[i]), cov)
        assert math.cos(true.z[2]) < 0
        assert not pl.odometry_disagrees(true, odometry, dist, p)
        assert pl.odometry_disagrees(pl.Loop(j, i, true.z + along, cov), odometry, dist, p)
        # an along-only loop (a street of blank facades) is judged across the road only
        free = pl.Loop(j, i, true.z + along, cov, along_only=True)
        assert not pl.odometry_disagrees(free, odometry, dist, p)
        across = pl.Loop(j, i, true.z + along[[1, 0, 2]], cov, along_only=True)
        assert pl.odometry_disagrees(across, odometry, dist, p)
    same = pl.Loop(10, 2 * n - 10, np.array([4.5, 0.0, 0.0]), cov)  # not opposite: not judged
    assert not pl.odometry_disagrees(same, odometry, dist, p)
    off = dataclasses.replace(p, loop_opposite_odo_q_xy=0.0)
    assert not pl.odometry_disagrees(pl.Loop(10, n, along, cov), odometry, dist, off)


def _coarse_scene(walls: np.ndarray, route: np.ndarray) -> tuple[pm.KeyframeScans, object]:
    scans = pm.KeyframeScans(route, [_scan(q, walls) for q in route], np.zeros(2))
    return scans, pm.field_of(pm.build_grid(scans, 0.4), 0.6, 30)


def test_pruned_coarse_search_answers_as_the_exhaustive_one() -> None:
    """Branch and bound (``match_pruned``) gives the exhaustive search's pose and score to
    the bit, the same scores wherever it scores, and the same side of ``keep`` for both
    ambiguity ratios, on a street of blank facades (ambiguous along it), facades every 4 m
    (ambiguous across) and a lattice; and it leaves most of the volume unscored."""
    street = np.array([[-60.0, -8.0, 260.0, -8.0], [-60.0, 8.0, 260.0, 8.0]])
    rows = np.array([[-60.0, y, 260.0, y] for y in np.arange(-10.0, 10.1, 4.0)])
    line = _route([(0.0, 0.0), (100.0, 0.0)])
    scenes = [
        (street, line, np.array([50.0, 1.0, 0.02])),
        (rows, line, np.array([50.0, 1.0, 0.02])),
    ]
    scenes.append((_lattice(), _route([(25.0, 25.0), (45.0, 25.0)]), np.array([30.0, 26.0, 0.3])))
    rng = np.random.default_rng(5)
    excl, excl_yaw, keep = 2.0, np.deg2rad(4.0), 0.8
    pruned_share = []
    decisions = set()
    for walls, route, truth in scenes:
        _, window = _coarse_scene(walls, route)
        points = _scan(truth, walls)
        for _ in range(4):
            guess = truth + np.array([*rng.uniform(-1.5, 1.5, 2), np.deg2rad(rng.uniform(-3, 3))])
            search = pm.Search(0.4, 0.6, float(rng.uniform(2.0, 5.0)), 6.0, 1.0)
            pe, be, ve, ye = pm.correlate(window, search, guess, points)
            pp, bp, vp, yp = pm.correlate_coarse(window, search, guess, points, keep)
            assert np.array_equal(pe, pp) and be == bp and np.array_equal(ye, yp)
            scored = np.isfinite(vp)
            assert np.array_equal(ve[scored], vp[scored])
            pruned_share.append(1.0 - scored.mean())
            for name, args in (("second", ()), ("across", (float(guess[2]),))):
                fn = pm.second_best if name == "second" else pm.second_best_across
                exact = fn(ve, ye, 0.4, excl, excl_yaw, *args) / be
                pruned = fn(vp, yp, 0.4, excl, excl_yaw, *args) / bp
                assert (exact > keep) == (pruned > keep)
                assert exact <= keep or exact == pruned
                decisions.add((name, bool(exact > keep)))
    assert len(decisions) == 4  # both ratios seen on both sides of keep
    assert np.median(pruned_share) > 0.5


def test_the_back_end_match_is_the_same_pruned_or_not() -> None:
    walls = np.array([[-60.0, -8.0, 260.0, -8.0], [-60.0, 8.0, 260.0, 8.0]])
    scans, coarse = _coarse_scene(walls, _route([(0.0, 0.0), (100.0, 0.0)]))
    fine = pm.field_of(pm.build_grid(scans, 0.2), 0.4, 10)
    truth = np.array([50.0, 1.0, 0.02])
    guess = truth + np.array([1.6, -0.8, np.deg2rad(2.0)])
    args = (pm.Search(0.4, 0.6, 5.0, 6.0, 1.0), pm.Search(0.2, 0.4, 0.6, 1.5, 0.25), guess)
    rest = (_scan(truth, walls), 2.0, np.deg2rad(4.0))
    a = pm.match(coarse, fine, *args, *rest)
    b = pm.match(coarse, fine, *args, *rest, 0.8, mp.dilate(coarse.field, mp.BLOCK))
    assert np.array_equal(a.pose, b.pose) and a.score == b.score and a.second == b.second
    assert a.second > 0.8 >= a.second_across and b.second_across <= 0.8


def test_dilation_is_the_block_maximum() -> None:
    field = np.random.default_rng(6).random((23, 31)).astype(np.float32)
    out = mp.dilate(field, 3)
    for r in range(23):
        for c in range(31):
            assert out[r, c] == field[r : r + 4, c : c + 4].max()


def test_submap_runs_keep_each_submap_on_one_thread() -> None:
    centres = [7, 7, 3, 9, 3, 7, 1, 9, 9, 2]
    runs = pl.submap_runs(centres, 2)
    assert sorted(np.concatenate(runs).tolist()) == list(range(len(centres)))
    owner = {c: k for k, run in enumerate(runs) for c in (centres[n] for n in run.tolist())}
    for k, run in enumerate(runs):
        assert all(owner[centres[n]] == k for n in run.tolist())
        assert all(
            np.diff([n for n in run.tolist() if centres[n] == c]).min(initial=1) > 0 for c in owner
        )
    assert abs(len(runs[0]) - len(runs[1])) <= 3
    assert [r.tolist() for r in pl.submap_runs(centres, 1)] == [[0, 1, 5, 2, 4, 3, 7, 8, 6, 9]]
    assert [r.tolist() for r in pl.submap_runs([], 2)] == [[]]


def test_local_cloud_keeps_the_first_point_of_each_cell_in_order() -> None:
    """The compiled one-point-per-cell pass against its definition in numpy (the cell
    keys' first occurrences, in point order), to the bit, on random scans and poses."""
    rng = np.random.default_rng(5)
    for _ in range(40):
        poses = np.column_stack(
            [rng.uniform(-500, 500, 6), rng.uniform(-500, 500, 6), rng.uniform(-4, 4, 6)]
        )
        points = [rng.normal(0, 15, (int(rng.integers(1, 800)), 2)) for _ in range(6)]
        scans = pm.PlacedScans(poses, points)
        cell = float(rng.choice([0.05, 0.2, 0.4]))
        got = pm.local_cloud(scans, [0, 2, 3, 5], 2, cell)
        world = np.concatenate([scans.world(q) for q in (0, 2, 3, 5)])
        c, s = np.cos(poses[2, 2]), np.sin(poses[2, 2])
        d = world - poses[2, :2]
        local = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])
        keys = np.floor(local / cell).astype(np.int64)
        _, first = np.unique(keys, axis=0, return_index=True)
        want = local[np.sort(first)]
        assert got.shape == want.shape and got.tobytes() == want.tobytes()
