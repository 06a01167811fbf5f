"""The drive generator: determinism, file formats, ray-cast geometry, sensor truth."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from shared_paths import REAL_PARAM

from slam_core.calibration import EncoderParams
from slam_core.errors import ParameterError
from slam_core.io.csvwrite import csv_bytes
from slam_core.io.paramfiles import read_calibration
from slam_core.io.paramwrite import write_param_dir
from slam_core.synth import SynthConfig, build_scene, generate_drive
from slam_core.synth.config import KAIST_LIDAR_ROTATION, KAIST_LIDAR_TRANSLATION
from slam_core.synth.raycast import _hit_box, beam_directions, box_table, build_grid, cast_scans

SENSOR_FILES = ("lidar.csv", "encoder.csv", "fog.csv")
PARAM_NAMES = (
    "EncoderParameter.txt",
    "lidar_param.txt",
    "stereo_param.txt",
    "Vehicle2Lidar.txt",
    "Vehicle2FOG.txt",
    "Vehicle2Stereo.txt",
    "left_camera.yaml",
    "right_camera.yaml",
)


@pytest.fixture(scope="module")
def noisy_drive(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("noisy")
    return out, generate_drive(out, 40.0, seed=7)


@pytest.fixture(scope="module")
def clean_drive(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("clean")
    return out, generate_drive(out, 60.0, seed=11, config=SynthConfig().noiseless())


def _read_rows(path: Path) -> list[list[str]]:
    return [line.split(",") for line in path.read_text().splitlines()]


# --- determinism and file shapes ----------------------------------------------------


def test_same_seed_same_bytes_other_seed_differs(
    tmp_path: Path, noisy_drive: tuple[Path, dict]
) -> None:
    first, _ = noisy_drive
    again = tmp_path / "again"
    other = tmp_path / "other"
    generate_drive(again, 40.0, seed=7)
    generate_drive(other, 40.0, seed=8)
    names = [f"sensor_data/{n}" for n in SENSOR_FILES] + ["ground_truth.tum", "synth.json"]
    names += [f"param/{n}" for n in PARAM_NAMES]
    for name in names:
        assert (first / name).read_bytes() == (again / name).read_bytes(), name
    for name in ("sensor_data/lidar.csv", "sensor_data/encoder.csv", "ground_truth.tum"):
        assert (first / name).read_bytes() != (other / name).read_bytes(), name


def test_sensor_files_parse_by_shape(noisy_drive: tuple[Path, dict]) -> None:
    out, report = noisy_drive
    expected_columns = {"lidar.csv": 1 + 286, "encoder.csv": 3, "fog.csv": 4}
    expected_rate = {"lidar.csv": 100.0, "encoder.csv": 100.0, "fog.csv": 1000.0}
    for name, n_columns in expected_columns.items():
        rows = _read_rows(out / "sensor_data" / name)
        assert {len(r) for r in rows} == {n_columns}, name
        assert all(len(r[0]) == 19 and r[0].isdigit() for r in rows), name
        stamps = np.array([int(r[0]) for r in rows], dtype=np.int64)
        assert np.all(np.diff(stamps) > 0), name
        assert abs(stamps[0] - 1_544_582_648_000_000_000) < 10**9
        rate = (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1e9)
        assert rate == pytest.approx(expected_rate[name], rel=0.01), name
        if name == "encoder.csv":
            counts = np.array([[int(v) for v in r[1:]] for r in rows])
            assert np.all(np.diff(counts, axis=0) >= 0)  # the car never reverses
        else:
            values = np.array([[float(v) for v in r[1:]] for r in rows])
            assert np.all(np.isfinite(values))
            if name == "lidar.csv":
                assert values.min() >= 0.0 and values.max() <= 80.0
                assert 0.2 < np.count_nonzero(values) / values.size < 1.0
    counts = report["counts"]
    assert counts["lidar_scans"] == len(_read_rows(out / "sensor_data" / "lidar.csv"))
    gt_lines = (out / "ground_truth.tum").read_text().splitlines()
    enc_rows = _read_rows(out / "sensor_data" / "encoder.csv")
    assert len(gt_lines) == len(enc_rows) == counts["encoder_rows"]
    for line, row in zip(gt_lines[:50], enc_rows[:50], strict=True):
        cells = line.split()
        assert len(cells) == 8
        whole, frac = cells[0].split(".")
        assert len(frac) == 9 and int(whole + frac) == int(row[0])
        assert float(cells[3]) == 0.0  # the vehicle origin is on the ground
    stored = json.loads((out / "synth.json").read_text())
    assert stored["seed"] == 7 and stored["config"]["n_beams"] == 286
    assert stored["true"]["left_diameter_m"] != stored["nominal"]["left_diameter_m"]


def test_open_dataset_reads_the_drive(noisy_drive: tuple[Path, dict]) -> None:
    from slam_core.io.dataset import open_dataset

    out, report = noisy_drive
    ds = open_dataset(out)
    assert ds.lidar_ranges.shape == (report["counts"]["lidar_scans"], 286)
    assert ds.encoder_counts.dtype == np.int64 and ds.fog_delta.shape[1] == 3
    assert ds.ground_truth is not None and len(ds.ground_truth) == len(ds.encoder_t)
    np.testing.assert_allclose(ds.ground_truth.poses[0], 0.0, atol=1e-9)


# --- parameter files ---------------------------------------------------------------


def test_default_param_files_are_the_real_ones_byte_for_byte(
    noisy_drive: tuple[Path, dict],
) -> None:
    out, _ = noisy_drive
    for name in PARAM_NAMES:
        assert (out / "param" / name).read_bytes() == (REAL_PARAM / name).read_bytes(), name


def _structure(text: bytes) -> list[tuple[str, int, bytes]]:
    """Per line: its key (text before ':' or the comment marker), number count, line end."""
    out = []
    for raw in text.splitlines(keepends=True):
        ending = b"\r\n" if raw.endswith(b"\r\n") else b"\n"
        line = raw.decode().rstrip("\r\n")
        key = line.split(":")[0] if ":" in line else line[:1]
        numbers = len(line.split(":", 1)[1].split()) if ":" in line else 0
        out.append((key, numbers, ending))
    return out


def test_custom_param_files_keep_the_real_line_structure(tmp_path: Path) -> None:
    config = SynthConfig(left_diameter_m=0.7, wheel_base_m=1.6, stereo_baseline_mm=300.5)
    config = config.with_level_lidar(n_beams=180, start_deg=-90.0, end_deg=90.0)
    cal = config.nominal_calibration()
    write_param_dir(tmp_path, cal)
    for name in PARAM_NAMES:
        if name.endswith(".yaml"):
            continue
        real = _structure((REAL_PARAM / name).read_bytes())
        ours = _structure((tmp_path / name).read_bytes())
        assert [k for k, _, _ in ours] == [k for k, _, _ in real], name
        assert [e for _, _, e in ours] == [e for _, _, e in real], name
        # Key lines hold as many numbers as the real ones (plus the unit in parentheses).
        assert [n for _, n, _ in ours] == [n for _, n, _ in real], name
    back = read_calibration(tmp_path)
    assert back.encoder == cal.encoder
    assert back.lidar.beam_angles(180) == pytest.approx(cal.lidar.beam_angles(180))
    np.testing.assert_array_equal(back.vehicle_to_lidar.rotation, np.eye(3))
    assert back.stereo_baseline_m == pytest.approx(0.3005, abs=1e-12)
    assert back.left_camera is not None
    np.testing.assert_array_equal(back.left_camera.projection, cal.left_camera.projection)  # type: ignore[union-attr]


# --- ray casting in hand-made worlds ------------------------------------------------


def _wall(x_face: float, height: float = 10.0, thickness: float = 1.0) -> np.ndarray:
    """A long wall whose near face is the plane x = x_face."""
    return box_table(
        np.array([[x_face + thickness / 2, 0.0]]),
        np.array([[thickness / 2, 500.0]]),
        np.zeros(1),
        np.array([[0.0, height]]),
    )


def test_level_lidar_sees_a_wall_at_its_distance() -> None:
    grid = build_grid(_wall(20.0))
    angles = np.deg2rad(np.array([-60.0, -30.0, 0.0, 30.0, 60.0, 120.0]))
    dirs = beam_directions(angles, np.eye(3))
    mount = np.array([1.0, 0.0, 1.0])  # 1 m ahead of the vehicle origin, 1 m up
    pose = np.array([[3.0, 0.0, 0.0]])
    ranges = cast_scans(grid, pose, dirs, mount, 80.0)[0]
    expected = (20.0 - 4.0) / np.cos(angles[:5])
    np.testing.assert_allclose(ranges[:5], expected, atol=1e-9)
    assert ranges[5] == 0.0  # looking backwards: nothing within range
    # Turned by 90 degrees, beam -90 deg (the vehicle's right) faces the wall ahead.
    side = cast_scans(grid, np.array([[3.0, 0.0, np.pi / 2]]), beam_directions(
        np.deg2rad(np.array([-90.0])), np.eye(3)), mount, 80.0)[0]  # fmt: skip
    np.testing.assert_allclose(side, [20.0 - 3.0], atol=1e-9)


def test_tilted_real_lidar_sees_ground_and_wall_where_geometry_says() -> None:
    rotation = np.array(KAIST_LIDAR_ROTATION).reshape(3, 3)
    mount = np.array(KAIST_LIDAR_TRANSLATION)

    # By hand: the lidar plane is spanned by R[:, 0] (vehicle left) and R[:, 1] (forward,
    # 37 deg up); beam a points along cos(a) R[:, 0] + sin(a) R[:, 1], normalised (the
    # file's 6-digit R is orthonormal only to ~1e-6).
    def direction(a_deg: float) -> np.ndarray:
        a = np.deg2rad(a_deg)
        d = np.cos(a) * rotation[:, 0] + np.sin(a) * rotation[:, 1]
        return d / np.linalg.norm(d)

    a_ground, a_up = np.deg2rad(-5.0), np.deg2rad(90.0)
    d_ground, d_up = direction(-5.0), direction(90.0)
    assert d_ground[2] < 0  # the first beam dips below level
    expected_ground = mount[2] / -d_ground[2]
    assert 25.0 < expected_ground < 40.0
    assert np.rad2deg(np.arcsin(d_up[2])) == pytest.approx(37.2, abs=0.3)
    x_face = 30.0
    expected_wall = (x_face - mount[0]) / d_up[0]  # forward beam reaches the wall face
    assert mount[2] + expected_wall * d_up[2] < 40.0  # below the wall top: a hit
    grid = build_grid(_wall(x_face, height=40.0))
    dirs = beam_directions(np.array([a_ground, a_up]), rotation)
    ranges = cast_scans(grid, np.zeros((1, 3)), dirs, mount, 80.0)[0]
    np.testing.assert_allclose(ranges, [expected_ground, expected_wall], rtol=1e-9)
    # A wall too low for the upward beam lets it pass into the sky.
    low = cast_scans(build_grid(_wall(x_face, height=5.0)), np.zeros((1, 3)), dirs, mount, 80.0)
    assert low[0, 1] == 0.0


def test_grid_traversal_matches_brute_force_over_all_boxes() -> None:
    rng = np.random.default_rng(0)
    n = 300
    boxes = box_table(
        rng.uniform(-100, 100, (n, 2)),
        rng.uniform(0.2, 8.0, (n, 2)),
        rng.uniform(-np.pi, np.pi, n),
        np.column_stack([np.zeros(n), rng.uniform(0.5, 30.0, n)]),
    )
    grid = build_grid(boxes, cell_m=3.0)
    poses = np.column_stack([rng.uniform(-120, 120, (40, 2)), rng.uniform(-np.pi, np.pi, 40)])
    rotation = np.array(KAIST_LIDAR_ROTATION).reshape(3, 3)
    angles = np.deg2rad(np.linspace(-5, 185, 91))
    dirs = beam_directions(angles, rotation)
    mount = np.array(KAIST_LIDAR_TRANSLATION)
    fast = cast_scans(grid, poses, dirs, mount, 80.0)
    for i, (x, y, yaw) in enumerate(poses):
        c, s = np.cos(yaw), np.sin(yaw)
        ox, oy = x + c * mount[0] - s * mount[1], y + s * mount[0] + c * mount[1]
        for b, d in enumerate(dirs):
            dx, dy, dz = c * d[0] - s * d[1], s * d[0] + c * d[1], d[2]
            best = min(_hit_box(boxes, k, ox, oy, mount[2], dx, dy, dz) for k in range(n))
            if dz < 0:
                best = min(best, mount[2] / -dz)
            expected = best if best <= 80.0 else 0.0
            assert fast[i, b] == pytest.approx(expected, abs=1e-9), (i, b)


# --- drive and sensor truth ---------------------------------------------------------


def test_route_revisits_streets_stops_and_keeps_urban_speeds() -> None:
    config = SynthConfig()
    drive = build_scene(5, 600.0, config).drive
    t = np.arange(0.0, 600.0, 0.5)
    speed = drive.speed_at(t)
    assert speed.max() <= config.speed_max_mps + 1e-9 and speed.min() >= 0.0
    assert len(drive.stops) >= 1 and drive.stops[:, 1].min() >= config.stop_min_s
    assert np.all(speed[(t > drive.stops[0, 0] + 0.5) & (t < drive.stops[0, :].sum() - 0.5)] == 0)
    moving = speed > 0.5
    assert np.median(speed[moving]) > 5.0
    # Revisits: poses 60 s or more apart that lie within one lane width of each other.
    xy = drive.pose_at(t)[:, :2]
    near = np.linalg.norm(xy[:, None, :] - xy[None, :, :], axis=2) < 5.0
    far_in_time = np.abs(t[:, None] - t[None, :]) > 60.0
    assert np.count_nonzero(np.any(near & far_in_time, axis=1)) / len(t) > 0.3
    # A shorter drive with the same seed is the start of the longer one.
    short = build_scene(5, 60.0, config).drive
    np.testing.assert_array_equal(short.pose_at(t[t < 45]), drive.pose_at(t[t < 45]))


def test_lidar_file_is_the_scene_seen_from_the_true_poses(clean_drive: tuple[Path, dict]) -> None:
    out, _ = clean_drive
    config = SynthConfig().noiseless()
    scene = build_scene(11, 60.0, config)
    rows = _read_rows(out / "sensor_data" / "lidar.csv")[::500]
    stamps = np.array([int(r[0]) for r in rows], dtype=np.int64)
    written = np.array([[float(v) for v in r[1:]] for r in rows])
    origin = int((out / "sensor_data" / "encoder.csv").read_text().split(",", 1)[0])
    poses = scene.drive.pose_at((stamps - origin) / 1e9)
    cal = config.nominal_calibration()
    dirs = beam_directions(cal.lidar.beam_angles(286), cal.vehicle_to_lidar.rotation)
    expected = cast_scans(scene.grid, poses, dirs, cal.vehicle_to_lidar.translation, 80.0)
    np.testing.assert_allclose(written, expected, atol=5e-4 + 1e-9)


def test_noiseless_encoder_ticks_measure_true_distance(clean_drive: tuple[Path, dict]) -> None:
    out, report = clean_drive
    enc = np.array([[int(v) for v in r] for r in _read_rows(out / "sensor_data" / "encoder.csv")])
    gt = np.array([[float(v) for v in line.split()[1:3]] for line in
                   (out / "ground_truth.tum").read_text().splitlines()])  # fmt: skip
    ticks = enc[:, 1:] - enc[0, 1:]
    diameters = np.array([report["true"]["left_diameter_m"], report["true"]["right_diameter_m"]])
    wheel = np.pi * diameters * ticks / 4096
    path = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(gt, axis=0), axis=1))])
    # Mean of both wheels = distance of the vehicle origin, to within one tick (0.5 mm).
    np.testing.assert_allclose(wheel.mean(axis=1), path, atol=np.pi * diameters.max() / 4096)
    assert report["true"]["left_diameter_m"] == SynthConfig().left_diameter_m


def test_noiseless_dead_reckoning_reproduces_ground_truth(clean_drive: tuple[Path, dict]) -> None:
    from slam_core.io.dataset import open_dataset
    from slam_core.motion import dead_reckon

    out, _ = clean_drive
    ds = open_dataset(out)
    assert ds.ground_truth is not None
    est = dead_reckon(ds.encoder_t, ds.encoder_counts, ds.fog_t, ds.fog_delta,
                      ds.calibration.encoder, ds.calibration.vehicle_to_fog)  # fmt: skip
    error = np.linalg.norm(est.xy - ds.ground_truth.xy, axis=1)
    assert error.max() < 0.03
    assert np.abs(est.yaw - ds.ground_truth.yaw).max() < 2e-3


def test_dead_reckoning_with_file_parameters_drifts(tmp_path: Path) -> None:
    from slam_core.io.dataset import open_dataset
    from slam_core.motion import dead_reckon

    report = generate_drive(tmp_path, 120.0, seed=3)
    ds = open_dataset(tmp_path)
    assert ds.ground_truth is not None

    def error_with(encoder: EncoderParams) -> float:
        est = dead_reckon(ds.encoder_t, ds.encoder_counts, ds.fog_t, ds.fog_delta, encoder,
                          ds.calibration.vehicle_to_fog)  # fmt: skip
        return float(np.linalg.norm(est.xy[-1] - ds.ground_truth.xy[-1]))  # type: ignore[union-attr]

    nominal = error_with(ds.calibration.encoder)
    true_wheels = dataclasses.replace(
        ds.calibration.encoder,
        left_diameter=report["true"]["left_diameter_m"],
        right_diameter=report["true"]["right_diameter_m"],
    )
    assert nominal > 1.0  # metres after two minutes: the filter has work to do
    assert error_with(true_wheels) < nominal + 1.0  # the gyro bias alone also drifts


# --- configuration and CSV text -----------------------------------------------------


def test_noiseless_switches_every_noise_source_off() -> None:
    clean = SynthConfig().noiseless()
    for name in ("range_noise_m", "dropout_prob", "diameter_error_max", "wheel_slip_sigma",
                 "gyro_bias_max_rad_s", "gyro_noise_rad", "gyro_tilt_noise_rad"):  # fmt: skip
        assert getattr(clean, name) == 0.0, name
    with pytest.raises(ParameterError):
        SynthConfig(lidar_rotation=(1.0, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 1.0))
    with pytest.raises(ParameterError):
        generate_drive(Path("unused"), -1.0, seed=0)


def test_level_lidar_drive_writes_180_beams(tmp_path: Path) -> None:
    config = SynthConfig().with_level_lidar(n_beams=180)
    report = generate_drive(tmp_path, 5.0, seed=2, config=config)
    rows = _read_rows(tmp_path / "sensor_data" / "lidar.csv")
    assert {len(r) for r in rows} == {181} and report["counts"]["lidar_beams"] == 180
    cal = read_calibration(tmp_path / "param")
    np.testing.assert_array_equal(cal.vehicle_to_lidar.rotation, np.eye(3))
    assert cal.lidar.start_angle_deg == -90.0 and cal.lidar.end_angle_deg == 90.0


def test_csv_text_round_trips_rounded_values() -> None:
    rng = np.random.default_rng(1)
    stamps = np.sort(rng.integers(10**18, 2 * 10**18, 200))
    values = rng.normal(0, 50, (200, 5))
    values[::7] = 0.0
    text = bytes(csv_bytes(stamps, values, 3)).decode()
    rows = [line.split(",") for line in text.splitlines()]
    assert [int(r[0]) for r in rows] == stamps.tolist()
    back = np.array([[float(v) for v in r[1:]] for r in rows])
    np.testing.assert_array_equal(back, np.round(values, 3))
    assert rows[0][1:] == ["0.0"] * 5  # no return prints as 0.0
