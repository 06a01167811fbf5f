from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pytest
from shared_paths import SHARED

from slam_core.errors import DatasetError
from slam_core.io.carmen import is_carmen_log, read_carmen
from slam_core.io.convert import convert_carmen, odometry_path
from slam_core.io.dataset import open_dataset
from slam_core.motion import odometry_of
from slam_core.odometry import DriftModel, drivable_path
from slam_core.trajectory import Trajectory

CARMEN = SHARED / "data" / "carmen"


@pytest.mark.parametrize(("name", "scans", "dropped"), [("intel", 906, 5), ("aces", 440, 1)])
def test_real_logs_read(name: str, scans: int, dropped: int) -> None:
    log = read_carmen(CARMEN / f"{name}-corrected.log.gz")
    assert log.ranges.shape == (scans, 180) and len(log.warnings) == dropped
    assert np.rad2deg(log.beam_angles[[0, 1, -1]]).tolist() == pytest.approx([-90, -89, 89])
    assert np.all(np.diff(log.scan_t) > 0) and np.all(np.diff(log.odometry.t_ns) > 0)
    assert log.ranges.max() < log.max_range  # "no return" readings became 0
    assert len(log.odometry) > 5 * scans
    assert is_carmen_log(log.path)


def _write(tmp_path: Path, lines: list[str], gz: bool = False) -> Path:
    text = "\n".join(lines) + "\n"
    path = tmp_path / ("log.gz" if gz else "log.txt")
    path.write_bytes(gzip.compress(text.encode()) if gz else text.encode())
    return path


def _flaser(t: float, n: int = 5, r: str = "1.5", x: float = 0.0) -> str:
    return f"FLASER {n} " + " ".join([r] * n) + f" {x} 0 0 {x} 0 0 {t} host {t}"


def test_plain_and_gzip_logs_and_robotlaser(tmp_path: Path) -> None:
    robot = (
        "ROBOTLASER1 0 -1.5708 3.14159 0.785398 20 0.01 0 5 1 2 3 4 25 0 "
        "1 2 0.1 1 2 0.1 0 0 0 0 0 12.5 host 12.5"
    )
    log = read_carmen(_write(tmp_path, ["# comment", "ODOM 0 0 0 0 0 0 1.0 h 1.0", robot]))
    assert log.ranges.tolist() == [[1, 2, 3, 4, 0]]  # 25 m is beyond the 20 m max range
    assert log.beam_angles == pytest.approx(-1.5708 + 0.785398 * np.arange(5))
    assert log.scan_poses[0].tolist() == [1, 2, 0.1] and log.scan_t[0] == 12_500_000_000
    gz = read_carmen(_write(tmp_path, [_flaser(1.0), _flaser(2.0, x=1)], gz=True))
    assert gz.ranges.shape == (2, 5) and gz.scan_poses[1, 0] == 1.0


@pytest.mark.parametrize(
    ("line", "pattern"),
    [
        (
            _flaser(1.0).replace("1.5", "x1", 1),
            r"line 2, range readings: FLASER: 'x1' is not a number",
        ),
        ("FLASER 5 1 2 3", r"line 2, range readings: .*line ends before range readings"),
        ("FLASER 2.5 1 2", r"line 2, num_readings: .*not a whole number"),
        (_flaser(1.0).replace("1.5", "-1.5", 1), r"line 2, range readings: .*negative range"),
        (_flaser(1.0).replace(" 0.0 0 0 0.0", " 0.0 nan 0 0.0"), r"line 2, .*NaN or inf"),
        (_flaser(3.0, n=6), r"line 2: FLASER: beam layout changed"),
        ("ODOM 0 0 zero 0 0 0 1 h 1", r"line 2, x y theta: ODOM: 'zero' is not a number"),
    ],
)
def test_malformed_lines_are_named(tmp_path: Path, line: str, pattern: str) -> None:
    first = _flaser(0.5) if "layout" in pattern else "ODOM 0 0 0 0 0 0 0.1 h 0.1"
    with pytest.raises(DatasetError, match=pattern):
        read_carmen(_write(tmp_path, [first, line, _flaser(9.0)]))


def test_no_scans_and_broken_gzip(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="no FLASER or ROBOTLASER1 scans"):
        read_carmen(_write(tmp_path, ["ODOM 0 0 0 0 0 0 1 h 1"]))
    bad = tmp_path / "bad.gz"
    bad.write_bytes(gzip.compress(b"FLASER 180 1 2 3" * 100)[:40])
    with pytest.raises(DatasetError, match="corrupt or truncated gzip"):
        read_carmen(bad)


def test_drivable_path_passes_through_every_pose() -> None:
    rng = np.random.default_rng(7)
    t = 10**18 + np.cumsum(rng.integers(200, 2000, 60)) * 1_000_000
    poses = np.cumsum(rng.normal(0, [0.5, 0.5, 0.4], (60, 3)), axis=0)
    path = drivable_path(Trajectory(t.astype(np.int64), poses), 50.0)
    assert np.allclose(path.trajectory.interpolate(t), poses, atol=1e-9)
    assert np.allclose(np.cumsum(path.d_yaw), path.poses[1:, 2] - path.poses[0, 2])


@pytest.mark.parametrize(("name", "tolerance"), [("aces", 0.01), ("intel", 0.10)])
def test_converter_round_trip(tmp_path: Path, name: str, tolerance: float) -> None:
    """Dead reckoning of the converted dataset reproduces the log's poses at every scan.

    The tolerance covers tick quantisation and the encoder steps where the rotate-drive-
    rotate phases of one reference step meet inside one sample (intel has sharp corrections).
    """
    src = CARMEN / f"{name}-corrected.log.gz"
    convert_carmen(src, tmp_path / "d")
    ds = open_dataset(tmp_path / "d")
    log = read_carmen(src)
    assert np.array_equal(ds.lidar_t, log.scan_t)
    assert np.allclose(ds.lidar_ranges, log.ranges, atol=5e-4)
    assert np.rad2deg(ds.beam_angles()) == pytest.approx(np.rad2deg(log.beam_angles))
    assert ds.ground_truth is not None
    odo = odometry_of(ds)
    start = log.reference.poses[0]
    c, s = np.cos(start[2]), np.sin(start[2])
    xy = odo.xy @ np.array([[c, s], [-s, c]]) + start[:2]  # dead reckoning starts at 0
    at_scans = Trajectory(odo.t_ns, np.column_stack([xy, odo.yaw + start[2]])).interpolate(
        log.scan_t
    )
    err = np.linalg.norm(at_scans[:, :2] - log.reference.xy, axis=1)
    assert err.max() < tolerance


def test_drifted_conversion_matches_the_direct_drift(tmp_path: Path) -> None:
    src = CARMEN / "aces-corrected.log.gz"
    model = DriftModel(scale_error=0.03, yaw_bias=0.004)
    convert_carmen(src, tmp_path / "d", drift=model, seed=5)
    direct = odometry_path(read_carmen(src), model, seed=5).trajectory
    odo = odometry_of(open_dataset(tmp_path / "d"))
    rel_direct = direct.poses - direct.poses[0]
    assert np.abs(odo.yaw - rel_direct[:, 2]).max() < 1e-6
    start = direct.poses[0]
    c, s = np.cos(start[2]), np.sin(start[2])
    xy = odo.xy @ np.array([[c, s], [-s, c]]) + start[:2]
    assert np.linalg.norm(xy - direct.xy, axis=1).max() < 0.02
    # ... and it drifts: metres away from the reference by the end
    assert np.linalg.norm(direct.xy[-1] - read_carmen(src).reference.xy[-1]) > 1.0


def test_open_dataset_takes_a_carmen_log_with_its_own_odometry(tmp_path: Path) -> None:
    src = CARMEN / "aces-corrected.log.gz"
    ds = open_dataset(src)
    log = read_carmen(src)
    assert ds.source_format == "carmen" and ds.n_beams == 180
    assert np.array_equal(ds.lidar_t, log.scan_t)
    assert odometry_of(ds) is ds.odometry and np.array_equal(ds.odometry.t_ns, log.odometry.t_ns)
    assert ds.calibration.lidar.start_angle_deg == -90.0
    # ... also as the one log in a folder
    (tmp_path / "robot").mkdir()
    (tmp_path / "robot" / "aces.log.gz").write_bytes(src.read_bytes())
    assert open_dataset(tmp_path / "robot").lidar_ranges.shape == (440, 180)


def test_slam_run_with_loop_closure_on_a_converted_log(tmp_path: Path) -> None:
    """The whole product path on real scans: a converted ACES log with drifting odometry,
    ``run_slam`` with the likelihood field and the pose-graph back end, artefacts written;
    the tolerance is the issue's target, out of reach of the drifting odometry (~16 m) and
    of the filter alone on this seed (0.48 m, bench/RESULTS.md)."""
    import json

    from slam_core.config import RunParams
    from slam_core.pipeline import run_slam

    convert_carmen(CARMEN / "aces-corrected.log.gz", tmp_path / "d", drift=DriftModel(), seed=0)
    params = RunParams(
        resolution=0.05, min_range=0.1, max_range=40.0, update_distance=0.0, update_yaw=0.0,
        yaw_offsets=10, yaw_step_deg=0.3, yaw_sigma_deg=2.0, offset_sigma=0.15,
        correlation="field", field_sigma=0.2, loop_closure=True, frame_every=0, video=False,
    )  # fmt: skip
    summary = run_slam(tmp_path / "d", tmp_path / "out", params, progress=False)
    err = summary["trajectory_error"]
    slam = err["slam"]["aligned"]["rmse"]
    dr = err["dead_reckoning"]["aligned"]["rmse"]
    assert dr > 10.0 and slam < 0.3 and slam < 0.1 * dr, (slam, dr)
    loops = json.loads((tmp_path / "out" / "summary.json").read_text())["filter"]["loop_closure"]
    assert loops["loops"] > 10 and loops["loops_active"] > 10
    assert (tmp_path / "out" / "occupancy.png").is_file()
