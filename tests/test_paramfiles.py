from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from slam_core.errors import DatasetError
from slam_core.io.paramfiles import (
    parse_camera,
    parse_encoder,
    parse_extrinsic,
    parse_lidar,
    read_calibration,
)


def test_real_files_parse(real_param_dir: Path) -> None:
    cal = read_calibration(real_param_dir)
    assert cal.encoder.resolution == 4096
    assert cal.encoder.left_diameter == pytest.approx(0.623479)
    assert cal.encoder.right_diameter == pytest.approx(0.622806)
    assert cal.encoder.wheel_base == pytest.approx(1.52439)
    assert (cal.lidar.start_angle_deg, cal.lidar.end_angle_deg) == (-5.0, 185.0)
    assert cal.lidar.max_range == 80.0
    assert cal.stereo_baseline_m == pytest.approx(0.4751436, abs=1e-7)
    assert cal.vehicle_to_lidar.rotation[0, 1] == pytest.approx(0.796097)
    assert np.allclose(cal.vehicle_to_lidar.translation, [0.8349, -0.0126869, 1.76416])
    assert np.allclose(cal.vehicle_to_fog.rotation, np.eye(3))
    assert cal.vehicle_to_stereo is not None
    assert np.allclose(cal.vehicle_to_stereo.translation, [1.64239, 0.247401, 1.58411])
    left, right = cal.left_camera, cal.right_camera
    assert left is not None and right is not None
    assert (left.width, left.height) == (1280, 560)
    fx = left.projection[0, 0]
    assert fx == pytest.approx(775.37, abs=0.01)
    assert left.projection[1, 1] == pytest.approx(fx)
    assert left.projection[0, 2] == pytest.approx(619.47, abs=0.01)
    assert right.projection[0, 3] == pytest.approx(-fx * cal.stereo_baseline_m, rel=1e-4)
    assert left.distortion.shape == (5,)


def test_real_stereo_file_has_crlf_and_parses(real_param_dir: Path) -> None:
    assert b"\r\n" in (real_param_dir / "stereo_param.txt").read_bytes()
    assert read_calibration(real_param_dir).stereo_baseline_m == pytest.approx(0.475, abs=1e-3)


def test_crlf_everywhere_parses_the_same(real_param_dir: Path, tmp_path: Path) -> None:
    crlf = tmp_path / "param"
    crlf.mkdir()
    for f in real_param_dir.iterdir():
        text = f.read_bytes().replace(b"\r\n", b"\n").replace(b"\n", b"\r\n")
        (crlf / f.name).write_bytes(text)
    a, b = read_calibration(real_param_dir), read_calibration(crlf)
    assert a.encoder == b.encoder and a.lidar == b.lidar
    assert np.array_equal(a.vehicle_to_lidar.rotation, b.vehicle_to_lidar.rotation)
    assert a.left_camera is not None and b.left_camera is not None
    assert np.array_equal(a.left_camera.projection, b.left_camera.projection)


def test_beam_angles_follow_the_file(real_param_dir: Path) -> None:
    lidar = read_calibration(real_param_dir).lidar
    angles = np.rad2deg(lidar.beam_angles(286))
    assert angles[0] == pytest.approx(-5.0) and angles[-1] == pytest.approx(185.0)
    assert np.allclose(np.diff(angles), 190 / 285)
    assert np.rad2deg(lidar.beam_angles(181))[90] == pytest.approx(90.0)


def test_missing_key_names_file_and_key() -> None:
    text = "Encoder resolution: 4096\nEncoder left wheel diameter: 0.62\nEncoder wheel base: 1.5\n"
    with pytest.raises(DatasetError, match=r"EncoderParameter.txt.*right wheel diameter"):
        parse_encoder(text, "EncoderParameter.txt")


def test_non_numeric_value_names_line() -> None:
    text = "title\nFOV: 190 (degree)\nStart angle: abc (degree)\nEnd angle: 185\n"
    with pytest.raises(DatasetError, match=r"lidar_param.txt, line 3, start angle: 'abc'"):
        parse_lidar(text, "lidar_param.txt")


def test_non_finite_and_bad_values_refused() -> None:
    good = "FOV: 190\nStart angle: -5\nEnd angle: 185\nAngular resolution: 0.666\nMax range: 80\n"
    with pytest.raises(DatasetError, match="line 5.*not finite"):
        parse_lidar(good.replace("80", "inf"), "lidar_param.txt")
    with pytest.raises(DatasetError, match="must be positive"):
        parse_lidar(good.replace("80", "-1"), "lidar_param.txt")
    with pytest.raises(DatasetError, match="end angle"):
        parse_lidar(good.replace("185", "-10"), "lidar_param.txt")


def test_extrinsic_wrong_count_and_not_rotation() -> None:
    with pytest.raises(DatasetError, match=r"line 1, r: expected 9 numbers, found 8"):
        parse_extrinsic("R: 1 0 0 0 1 0 0 0\nT: 0 0 0\n", "Vehicle2Lidar.txt")
    with pytest.raises(DatasetError, match="not a rotation"):
        parse_extrinsic("R: 1 0 0 0 2 0 0 0 1\nT: 0 0 0\n", "Vehicle2Lidar.txt")


def test_camera_yaml_errors_name_the_problem(real_param_dir: Path) -> None:
    text = (real_param_dir / "left_camera.yaml").read_text()
    with pytest.raises(DatasetError, match="projection_matrix"):
        parse_camera(text.replace("projection_matrix", "projection_matrixx"), "left_camera.yaml")
    broken = text.replace("data: [ 8.169", "data: [ 8.169 8.1", 1)
    with pytest.raises(DatasetError, match=r"left_camera.yaml.*not valid OpenCV YAML"):
        parse_camera(broken, "left_camera.yaml")


def test_missing_required_file_and_partial_stereo(real_param_dir: Path, tmp_path: Path) -> None:
    param = tmp_path / "param"
    shutil.copytree(real_param_dir, param)
    (param / "right_camera.yaml").unlink()
    with pytest.raises(DatasetError, match="stereo calibration incomplete: missing right_camera"):
        read_calibration(param)
    for name in ("stereo_param.txt", "Vehicle2Stereo.txt", "left_camera.yaml"):
        (param / name).unlink()
    assert read_calibration(param).left_camera is None
    (param / "Vehicle2FOG.txt").unlink()
    with pytest.raises(DatasetError, match=r"Vehicle2FOG.txt: missing parameter file"):
        read_calibration(param)
