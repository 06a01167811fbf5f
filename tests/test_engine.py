"""End-to-end tests of the SLAM engine on a small 2D world ray-cast here.

The world is a city block: an outer wall and a few rectangular buildings; the car drives a
loop around the centre block. Odometry is the ground truth with a wheel scale error and a
gyro bias, so dead reckoning drifts and SLAM must beat it.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from slam_core.backend import final_result
from slam_core.calibration import Extrinsic
from slam_core.config import RunParams
from slam_core.engine import SlamEngine, SlamInputs
from slam_core.errors import ParameterError, SlamError
from slam_core.se2 import compose, relative_motion
from slam_core.trajectory import Trajectory


def _boxes_to_segments(boxes: list[tuple[float, float, float, float]]) -> np.ndarray:
    segs = []
    for x0, y0, x1, y1 in boxes:
        segs += [
            (x0, y0, x1, y0),
            (x1, y0, x1, y1),
            (x1, y1, x0, y1),
            (x0, y1, x0, y0),
        ]
    return np.array(segs, dtype=np.float64)


def city_segments() -> np.ndarray:
    """(M, 4) wall segments [x0, y0, x1, y1] (m): outer wall and irregular buildings."""
    boxes = [(-30.0, -30.0, 130.0, 90.0)]  # outer wall
    # Centre block split in buildings with gaps, so the street has features along it.
    for x0 in (0.0, 22.0, 47.0, 70.0):
        boxes.append((x0 + 8.0, 8.0, x0 + 8.0 + 14.0 + (x0 % 5), 22.0))
        boxes.append((x0 + 8.0, 30.0, x0 + 8.0 + 12.0, 52.0 - (x0 % 7)))
    # Outer buildings facing the street.
    for x0 in (-20.0, 10.0, 35.0, 62.0, 95.0):
        boxes.append((x0, -26.0, x0 + 15.0, -14.0))
        boxes.append((x0 + 3.0, 74.0, x0 + 17.0, 86.0))
    for y0 in (-10.0, 20.0, 45.0):
        boxes.append((-27.0, y0, -16.0, y0 + 14.0))
        boxes.append((114.0, y0 + 4.0, 126.0, y0 + 16.0))
    return _boxes_to_segments(boxes)


def ray_cast(
    pose: np.ndarray, angles: np.ndarray, segs: np.ndarray, origin: np.ndarray, max_range: float
) -> np.ndarray:
    """(B,) ranges from the sensor at ``origin`` (vehicle frame) to the nearest wall; 0 = none."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    ox = pose[0] + c * origin[0] - s * origin[1]
    oy = pose[1] + s * origin[0] + c * origin[1]
    d = np.stack([np.cos(pose[2] + angles), np.sin(pose[2] + angles)], axis=1)  # (B, 2)
    p, q = segs[:, :2], segs[:, 2:] - segs[:, :2]  # (M, 2)
    denom = d[:, None, 0] * q[None, :, 1] - d[:, None, 1] * q[None, :, 0]
    wx, wy = p[None, :, 0] - ox, p[None, :, 1] - oy
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (wx * q[None, :, 1] - wy * q[None, :, 0]) / denom
        u = (wx * d[:, None, 1] - wy * d[:, None, 0]) / denom
    ok = (np.abs(denom) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
    t = np.where(ok, t, np.inf).min(axis=1)
    return np.where(t <= max_range, t, 0.0).astype(np.float32)


def loop_path(speed: float, rate_hz: float, laps: float) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth (T,) ns stamps and (T, 3) poses of a rounded-rectangle loop at ``speed``."""
    corners = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 60.0], [0.0, 60.0]])
    pts = []
    for i in range(4):
        a, b = corners[i], corners[(i + 1) % 4]
        n = int(np.linalg.norm(b - a) / 0.05)
        pts.append(a + (b - a) * np.linspace(0, 1, n, endpoint=False)[:, None])
    path = np.concatenate(pts)
    # Round the corners with a moving average, so yaw changes smoothly.
    kern = np.ones(200) / 200
    wrapped = np.concatenate([path[-100:], path, path[:99]])
    path = np.stack([np.convolve(wrapped[:, i], kern, mode="valid") for i in range(2)], axis=1)
    seg = np.linalg.norm(np.diff(path, axis=0, append=path[:1]), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    total = s[-1]
    n = int(laps * total / speed * rate_hz)
    t = np.arange(n) / rate_hz
    dist = speed * t
    closed = np.concatenate([path, path[:1]])
    x = np.interp(dist % total, s, closed[:, 0])
    y = np.interp(dist % total, s, closed[:, 1])
    yaw = np.unwrap(np.arctan2(np.gradient(y), np.gradient(x)))
    t_ns = (1_600_000_000 * 10**9 + (t * 1e9).round()).astype(np.int64)
    return t_ns, np.stack([x, y, yaw], axis=1)


def drifting_odometry(poses: np.ndarray, scale: float, yaw_bias_per_step: float) -> np.ndarray:
    """(T, 3) odometry: ground-truth increments with a distance scale error and a yaw bias."""
    inc = relative_motion(poses[:-1], poses[1:])
    inc[:, :2] *= scale
    inc[:, 2] += yaw_bias_per_step
    out = np.empty_like(poses)
    out[0] = poses[0]
    for i in range(1, len(poses)):
        out[i] = compose(out[i - 1 : i], inc[i - 1])[0]
    return out


def make_inputs(
    laps: float = 1.1,
    rate_hz: float = 10.0,
    n_beams: int = 181,
    yaw_bias: float = 0.004,
    scale: float = 1.03,
) -> tuple[SlamInputs, Trajectory]:
    """The loop's scans, odometry that reads ``scale`` times the distance driven with a
    gyro bias of ``yaw_bias`` rad/s, and the ground truth."""
    segs = city_segments()
    t_ns, gt = loop_path(speed=6.0, rate_hz=rate_hz, laps=laps)
    angles = np.deg2rad(np.linspace(-95.0, 95.0, n_beams))
    extr = Extrinsic(np.eye(3), np.array([0.8, 0.0, 1.5]))
    ranges = np.stack([ray_cast(p, angles, segs, extr.translation, 75.0) for p in gt])
    odo = drifting_odometry(gt, scale=scale, yaw_bias_per_step=yaw_bias / rate_hz)
    inputs = SlamInputs(t_ns, ranges, angles, extr, Trajectory(t_ns, odo))
    return inputs, Trajectory(t_ns, gt)


@pytest.fixture(scope="module")
def world() -> tuple[SlamInputs, Trajectory]:
    return make_inputs()


def _rmse_aligned(est: np.ndarray, ref: np.ndarray) -> float:
    """RMSE (m) of (N, 2) ``est`` against ``ref`` after the best SE(2) alignment (Umeyama)."""
    mu_e, mu_r = est.mean(0), ref.mean(0)
    h = (est - mu_e).T @ (ref - mu_r)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    rot = vt.T @ np.diag([1.0, d]) @ u.T
    aligned = (est - mu_e) @ rot.T + mu_r
    return float(np.sqrt(np.mean(np.sum((aligned - ref) ** 2, axis=1))))


FAST = {"particles": 30, "resolution": 0.25, "offsets_k": 3, "seed": 3}


def test_slam_beats_dead_reckoning(world: tuple[SlamInputs, Trajectory]) -> None:
    inputs, gt = world
    engine = SlamEngine(inputs, RunParams(**FAST))
    assert engine.run() == engine.n_scans == len(gt)
    traj, grid, stats = engine.result()
    slam = _rmse_aligned(traj.xy, gt.xy)
    dr = _rmse_aligned(inputs.odometry.xy, gt.xy)
    # Dead reckoning drifts by metres over the loop; the tolerance is out of its reach.
    assert dr > 2.5
    assert slam < 0.5, (slam, dr)
    assert stats["updates"] == engine.n_scans - 1
    assert grid.n_tiles > 0


@pytest.mark.parametrize(
    "extra",
    [
        {},
        {"heading_sigma_deg": 0.2, "heading_distance": 20.0},
        {"correlation": "field", "field_sigma": 0.3},
        {"free_stop": 0.4, "noise_xy_frac": 0.0, "noise_xy_per_sqrt_m": 0.02},
        {"scale_distance": 50.0, "heading_sigma_deg": 0.2},
    ],
)
def test_chunked_run_with_restore_is_bit_identical(
    world: tuple[SlamInputs, Trajectory], tmp_path: Path, extra: dict[str, Any]
) -> None:
    inputs, _ = world
    params = RunParams(**{**FAST, "scan_stride": 2, "particles": 20, **extra})
    whole = SlamEngine(inputs, params)
    whole.run()
    traj_a, grid_a, stats_a = whole.result()

    path = tmp_path / "state.npz"
    engine = SlamEngine(inputs, params)
    chunks = 0
    while not engine.done:
        engine.run(max_scans=37)
        engine.save_state(path)
        engine = SlamEngine.restore(inputs, params, path)
        chunks += 1
    assert chunks > 3
    traj_b, grid_b, stats_b = engine.result()
    assert np.array_equal(traj_a.poses, traj_b.poses)
    assert np.array_equal(traj_a.t_ns, traj_b.t_ns)
    dense_a, dense_b = grid_a.to_dense(), grid_b.to_dense()
    assert np.array_equal(dense_a.log_odds, dense_b.log_odds)
    assert np.array_equal(dense_a.origin, dense_b.origin)
    assert np.array_equal(whole.particles, engine.particles)
    assert stats_a["resamples"] == stats_b["resamples"]
    assert stats_a["odo_scale"] == stats_b["odo_scale"]
    assert not list(tmp_path.glob("*.tmp"))


def test_restore_refuses_other_params(world: tuple[SlamInputs, Trajectory], tmp_path: Path) -> None:
    inputs, _ = world
    params = RunParams(**{**FAST, "max_scans": 5})
    engine = SlamEngine(inputs, params)
    engine.run()
    path = engine.save_state(tmp_path / "s.npz")
    with pytest.raises(ParameterError):
        SlamEngine.restore(inputs, params.model_copy(update={"seed": 4}), path)
    other = SlamInputs(
        inputs.scan_t[1:],
        inputs.ranges[1:],
        inputs.beam_angles,
        inputs.lidar_extrinsic,
        inputs.odometry,
    )
    with pytest.raises(SlamError):
        SlamEngine.restore(other, params, path)


def test_same_seed_same_run_other_seed_other_run(world: tuple[SlamInputs, Trajectory]) -> None:
    inputs, _ = world
    params = RunParams(**{**FAST, "max_scans": 60})
    a, b = SlamEngine(inputs, params), SlamEngine(inputs, params)
    c = SlamEngine(inputs, params.model_copy(update={"seed": 99}))
    for e in (a, b, c):
        e.run()
    assert np.array_equal(a.particles, b.particles)
    assert not np.array_equal(a.particles, c.particles)


def test_bad_input_is_counted_not_fatal(world: tuple[SlamInputs, Trajectory]) -> None:
    inputs, gt = world
    n = 150
    ranges = inputs.ranges[:n].copy()
    ranges[40:45] = 0.0  # scans with no valid return
    ranges[50, :10] = np.nan
    t = inputs.scan_t[:n]
    odo = inputs.odometry.poses[:n].copy()
    odo[100:120] = odo[100]  # standing still for 2 s (the lidar keeps scanning)
    odo[120:] = odo[120:] - (odo[120] - odo[100])  # then drives on without a gap
    odo[130:, 0] += 40.0  # an encoder jump of 40 m in one scan
    bad = SlamInputs(t, ranges, inputs.beam_angles, inputs.lidar_extrinsic, Trajectory(t, odo))
    engine = SlamEngine(bad, RunParams(**FAST))
    engine.run()
    traj, _, stats = engine.result()
    assert stats["empty_scans"] == 5
    assert stats["odometry_jumps"] == 1
    assert stats["stationary_scans"] >= 18
    assert np.all(np.isfinite(traj.poses))
    # The jump is not followed: no step of the estimate is longer than 2 m.
    assert np.max(np.linalg.norm(np.diff(traj.xy, axis=0), axis=1)) < 2.0


def test_run_in_steps_and_progress(world: tuple[SlamInputs, Trajectory]) -> None:
    inputs, _ = world
    engine = SlamEngine(inputs, RunParams(**{**FAST, "scan_stride": 3, "max_scans": 100}))
    seen: list[int] = []
    assert engine.n_scans == 100
    assert engine.run(30, progress=seen.append) == 30
    assert engine.scans_done == 30 and not engine.done
    assert engine.run(progress=seen.append) == 70
    assert engine.done and sum(seen) == 100
    assert engine.run() == 0


def test_generated_city_drive_beats_dead_reckoning(tmp_path: Path) -> None:
    """A short drive of the project's generator (tilted 3D lidar, encoders, gyro), with a
    gyro bias and wheel-size error large enough that dead reckoning drifts by metres."""
    from slam_core.io.dataset import open_dataset
    from slam_core.metrics import trajectory_error
    from slam_core.pipeline import prepare_inputs
    from slam_core.synth import generate_drive
    from slam_core.synth.config import SynthConfig

    config = SynthConfig(
        gyro_bias_min_rad_s=2.0e-3,
        gyro_bias_max_rad_s=2.5e-3,
        diameter_error_min=0.01,
        diameter_error_max=0.012,
        first_stop=False,
    )
    generate_drive(tmp_path / "drive", 45.0, 11, config=config)
    ds = open_dataset(tmp_path / "drive")
    assert ds.ground_truth is not None
    params = RunParams()
    engine = SlamEngine(prepare_inputs(ds, params), params)
    engine.run()
    traj, _, stats = engine.result()
    slam = trajectory_error(traj, ds.ground_truth)["aligned"]["rmse"]  # type: ignore[index]
    dr = trajectory_error(engine.odometry_at_scans(), ds.ground_truth)["aligned"]["rmse"]  # type: ignore[index]
    assert dr > 1.0, dr
    assert slam < 0.5 * dr and slam < 0.6, (slam, dr)


def test_likelihood_field_beats_dead_reckoning(world: tuple[SlamInputs, Trajectory]) -> None:
    """The likelihood-field observation model on the loop (large gyro bias)."""
    inputs, gt = world
    engine = SlamEngine(inputs, RunParams(**FAST, correlation="field", field_sigma=0.3))
    engine.run()
    slam = _rmse_aligned(engine.trajectory().xy, gt.xy)
    dr = _rmse_aligned(inputs.odometry.xy, gt.xy)
    assert dr > 2.5
    assert slam < 0.5, (slam, dr)


def test_heading_prior_beats_dead_reckoning(world: tuple[SlamInputs, Trajectory]) -> None:
    """The gyro heading prior (off by default) still beats dead reckoning on the loop.

    The loop's gyro has a large bias, which the prior partly resists: 0.67 m here against
    about 0.3 m without it (bench/RESULTS.md), hence the looser bound.
    """
    inputs, gt = world
    # With the likelihood field instead of the count it gives 1.65 m here.
    engine = SlamEngine(inputs, RunParams(**FAST, heading_sigma_deg=0.2))
    engine.run()
    slam = _rmse_aligned(engine.trajectory().xy, gt.xy)
    dr = _rmse_aligned(inputs.odometry.xy, gt.xy)
    assert slam < 0.4 * dr, (slam, dr)
    assert engine.state_dict()["heading_ref"].shape == (1,)


@pytest.mark.parametrize("odometry_scale", [1.01, 1.0])
def test_online_scale_finds_the_wheel_error(odometry_scale: float) -> None:
    """Odometry reading 1 % too far: the online scale finds 1 / 1.01 within 0.3 %, which
    dead reckoning's 1.0 misses by 1 %; with true odometry it stays at 1 (only
    corrections move it)."""
    inputs, gt = make_inputs(scale=odometry_scale)
    engine = SlamEngine(inputs, RunParams(**FAST, scale_distance=50.0))
    engine.run()
    truth = 1.0 / odometry_scale
    assert abs(engine.stats()["odo_scale"] - truth) < 0.003, (engine.stats()["odo_scale"], truth)
    assert _rmse_aligned(engine.trajectory().xy, gt.xy) < 0.1
    assert SlamEngine(inputs, RunParams(**FAST, max_scans=50)).stats()["odo_scale"] == 1.0


def test_a_checkpoint_written_before_the_engine_split_restores() -> None:
    """tests/data/engine_state_v1.npz was saved mid-run by the engine of session 3 (one
    class). Restored, the engine holds every array of that file bit for bit (fields the
    file predates keep their initial values), and running on from it gives the same bytes
    as running on from the same state saved and restored in today's format.

    (The file's run is not compared with an uninterrupted run here: numpy picks its BLAS
    and SIMD kernels per CPU, so the filter's bytes are the same on one machine, not from
    one machine to another; bench/RESULTS.md, session 5.)"""
    data = Path(__file__).parent / "data"
    reference = json.loads((data / "engine_state_v1.json").read_text())
    inputs, _ = make_inputs(**reference["inputs"])
    params = RunParams(**reference["params"])
    engine = SlamEngine.restore(inputs, params, data / "engine_state_v1.npz")
    assert 0 < engine.scans_done < engine.n_scans
    with np.load(data / "engine_state_v1.npz") as stored:
        now = engine.state_dict()
        # the file's own header (format version, parameters, input fingerprint) aside
        for key in set(stored.files) - {"version", "params_json", "fingerprint"}:
            nan = stored[key].dtype.kind == "f"  # neff is NaN for the scans not run yet
            assert np.array_equal(now[key], stored[key], equal_nan=nan), key
    with tempfile.TemporaryDirectory() as tmp:
        again = SlamEngine.restore(inputs, params, engine.save_state(Path(tmp) / "v2.npz"))
    engine.run()
    again.run()
    a, b = engine.result(), again.result()
    assert np.array_equal(a[0].poses, b[0].poses)
    assert np.array_equal(a[1].to_dense().log_odds, b[1].to_dense().log_odds)
    assert np.array_equal(engine.particles, again.particles)


def test_loop_closure_on_the_calibrated_odometry_is_the_same_chunked(tmp_path: Path) -> None:
    """A good gyro (10 deg/h; the heading prior on): the back end chains the odometry
    calibrated to the filter, and a run in restored chunks gives the same bytes."""
    inputs, gt = make_inputs(yaw_bias=np.deg2rad(10.0) / 3600.0)
    params = RunParams(
        **{**FAST, "scan_stride": 2, "particles": 20, "heading_sigma_deg": 0.2},
        free_stop=0.4,
        loop_closure=True,
    )
    whole = SlamEngine(inputs, params)
    whole.run()
    a = final_result(whole, params)
    path = tmp_path / "state.npz"
    engine = SlamEngine(inputs, params)
    while not engine.done:
        engine.run(max_scans=53)
        engine.save_state(path)
        engine = SlamEngine.restore(inputs, params, path)
    b = final_result(engine, params)
    assert np.array_equal(a.trajectory.poses, b.trajectory.poses)
    assert np.array_equal(a.grid.to_dense().log_odds, b.grid.to_dense().log_odds)
    loops = a.stats["loop_closure"]
    # the 3 % wheel scale error, fitted to the filter's path
    assert abs(loops["odometry_scale"] * 1.03 - 1.0) < 0.005, loops
    truth = gt.interpolate(a.trajectory.t_ns)[:, :2]
    filt = whole.trajectory()
    # 0.16 m against the filter's 0.19 m and dead reckoning's 1.35 m
    assert _rmse_aligned(a.trajectory.xy, truth) < min(0.25, _rmse_aligned(filt.xy, truth))
