"""The pose-graph back end: SE(2) optimisation, robust loop edges, scan matching."""

from __future__ import annotations

import numpy as np
import pytest
from shared_paths import CARMEN

from slam_core import posegraph as pg


def _square(n_side: int = 10, step: float = 1.0) -> np.ndarray:
    """Poses around a square loop, ``n_side`` steps per side, ending at the start."""
    poses = [np.zeros(3)]
    for side in range(4):
        for q in range(n_side):
            inc = np.array([step, 0.0, np.pi / 2 if q == n_side - 1 else 0.0])
            poses.append(pg.oplus(poses[-1], inc))
        del side
    return np.array(poses)


def _chain_edges(poses: np.ndarray, sigma_xy: float = 0.05, sigma_yaw: float = 0.01) -> pg.Edges:
    edges = pg.Edges()
    info = pg.information(sigma_xy, sigma_yaw)
    for i in range(poses.shape[0] - 1):
        edges.add(i, i + 1, pg.between(poses[i], poses[i + 1]), info, False)
    return edges


def _drifted(poses: np.ndarray, yaw_per_step: float) -> np.ndarray:
    """The same steps with a heading bias added to each."""
    steps = pg.between(poses[:-1], poses[1:])
    out = [poses[0]]
    for z in steps:
        out.append(pg.oplus(out[-1], z + np.array([0.0, 0.0, yaw_per_step])))
    return np.array(out)


def test_between_oplus_roundtrip() -> None:
    rng = np.random.default_rng(1)
    a = rng.normal(size=(20, 3))
    b = rng.normal(size=(20, 3))
    back = pg.oplus(a, pg.between(a, b))
    np.testing.assert_allclose(back[:, :2], b[:, :2], atol=1e-12)
    np.testing.assert_allclose(pg.wrap(back[:, 2] - b[:, 2]), 0.0, atol=1e-12)


def test_consistent_edges_recover_exact_poses() -> None:
    truth = _square()
    edges = _chain_edges(truth)
    edges.add(0, truth.shape[0] - 1, pg.between(truth[0], truth[-1]), np.eye(3) * 400, True)
    start = truth + np.random.default_rng(0).normal(scale=[0.2, 0.2, 0.05], size=truth.shape)
    start[0] = truth[0]
    out = pg.optimise(start, edges)
    np.testing.assert_allclose(out[:, :2], truth[:, :2], atol=1e-6)
    np.testing.assert_allclose(pg.wrap(out[:, 2] - truth[:, 2]), 0.0, atol=1e-6)


def _loop_fix(false_edge: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    truth = _square()
    drifted = _drifted(truth, 0.01)
    edges = _chain_edges(drifted)
    loop_info = pg.information(0.05, 0.01)
    n = truth.shape[0]
    # loop edges: the end and a few nodes before it seen from the start, as a matcher would
    for a, b in ((0, n - 1), (1, n - 2), (0, n - 2)):
        edges.add(a, b, pg.between(truth[a], truth[b]), loop_info, True)
    if false_edge:  # node 20 (opposite corner) claimed 1 m from node 5
        edges.add(5, 20, np.array([1.0, 0.0, 0.0]), loop_info, True)
    out = drifted
    for phi in (1e4, 1e3, 1e2, 5.0):
        out = pg.optimise(out, edges, phi=phi)
    return truth, drifted, out


def test_loop_edge_corrects_drift() -> None:
    truth, drifted, out = _loop_fix(False)
    before = np.linalg.norm(drifted[:, :2] - truth[:, :2], axis=1).max()
    after = np.linalg.norm(out[:, :2] - truth[:, :2], axis=1).max()
    assert before > 1.0
    assert after < 0.1 * before


def test_false_loop_edge_is_switched_off() -> None:
    truth, drifted, out = _loop_fix(True)
    edges = _chain_edges(drifted)
    edges.add(5, 20, np.array([1.0, 0.0, 0.0]), pg.information(0.05, 0.01), True)
    w = pg.edge_weights(out, edges, 5.0)
    assert w[-1] < 0.01  # the false edge is switched off
    after = np.linalg.norm(out[:, :2] - truth[:, :2], axis=1).max()
    assert after < 0.3


def _room_scan(pose: np.ndarray, n_beams: int = 180) -> np.ndarray:
    """Vehicle-frame points of a 10 x 6 m room with a pillar, seen from ``pose``."""
    walls = [((-5, -3), (5, -3)), ((5, -3), (5, 3)), ((5, 3), (-5, 3)), ((-5, 3), (-5, -3))]
    walls += [((1, -1), (2, -1)), ((2, -1), (2, 0.5)), ((2, 0.5), (1, 0.5)), ((1, 0.5), (1, -1))]
    angles = np.linspace(-np.pi, np.pi, n_beams, endpoint=False)
    pts = []
    for a in angles:
        d = np.array([np.cos(pose[2] + a), np.sin(pose[2] + a)])
        best = np.inf
        for (x0, y0), (x1, y1) in walls:
            e = np.array([x1 - x0, y1 - y0], dtype=float)
            m = np.array([d, -e]).T
            if abs(np.linalg.det(m)) < 1e-12:
                continue
            t, u = np.linalg.solve(m, np.array([x0, y0]) - pose[:2])
            if t > 0 and 0 <= u <= 1:
                best = min(best, t)
        pts.append([best * np.cos(a), best * np.sin(a)])
    return np.array(pts)


def test_match_scan_recovers_offset() -> None:
    p = pg.BackendParams()
    map_poses = np.array([[-2.0, 0.0, 0.0], [-1.5, 1.0, 0.3]])
    points = [_room_scan(q) for q in map_poses]
    coarse = pg.build_grid(map_poses, points, np.zeros(2), p.coarse_resolution, params=p)
    fine = pg.build_grid(map_poses, points, np.zeros(2), p.fine_resolution, params=p)
    truth = np.array([-1.0, -1.5, 0.5])
    guess = truth + np.array([0.7, -0.5, np.deg2rad(4.0)])
    m = pg.match_scan(coarse, fine, guess, _room_scan(truth), p)
    assert np.hypot(*(m.pose[:2] - truth[:2])) < 0.05
    assert abs(pg.wrap(m.pose[2] - truth[2])) < np.deg2rad(0.5)
    # a rectangular room is nearly symmetric: the second peak is close, but clear
    assert m.score > p.min_score and m.second < 0.9


def test_keyframes_carry() -> None:
    poses = _square(n_side=20, step=0.25)
    key = pg.keyframes(poses, 0.5, np.inf)
    assert key[0] == 0 and key[-1] == poses.shape[0] - 1
    shifted = poses[key] + np.array([1.0, 2.0, 0.0])
    out = pg.carry(poses, key, shifted)
    np.testing.assert_allclose(out, poses + np.array([1.0, 2.0, 0.0]), atol=1e-12)


@pytest.mark.skipif(
    not (CARMEN / "aces-corrected.log.gz").exists(), reason="CARMEN logs not present"
)
def test_aces_backend_improves_a_drifted_trajectory() -> None:
    """Real ACES scans: the reference trajectory with a heading drift added, corrected by
    the back end (without running the particle filter, to stay fast)."""
    from slam_core.io.carmen import read_carmen
    from slam_core.metrics import align_se2

    log = read_carmen(CARMEN / "aces-corrected.log.gz")
    n = 280
    ref = log.reference.poses[:n]
    a = np.asarray(log.beam_angles, dtype=np.float64)
    dirs = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)
    tr = np.array([log.laser_offset_x, 0.0, 0.3])
    points = pg.scan_points(log.ranges[:n], dirs, tr, 0.1, 40.0)
    drifted = _drifted(ref, np.deg2rad(0.01))

    def rmse(x: np.ndarray) -> float:
        rot, t = align_se2(x[:, :2], ref[:, :2])
        return float(np.sqrt(((x[:, :2] @ rot.T + t - ref[:, :2]) ** 2).sum(axis=1).mean()))

    p = pg.BackendParams(rounds=2)
    result = pg.optimise_trajectory(drifted, points, tr[:2], p, odometry=drifted)
    assert result.n_loops > 0
    assert rmse(result.poses) < 0.5 * rmse(drifted)
