"""Writers for the dataset's ``param/`` files, in the exact text formats of the real car.

The real files are the reference: ``Key: value (unit)`` lines and ``*`` comment lines,
``RPY:`` / ``R:`` (9 numbers row-major, trailing space) / ``T:`` matrices, a CRLF line end
in ``stereo_param.txt``, and OpenCV FileStorage YAML (``%YAML:1.0``, ``!!opencv-matrix``,
OpenCV's ``%.16e`` numbers and its 71-column line wrapping) for the cameras. Writing the
real car's calibration reproduces the real files byte for byte.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np

from slam_core import fpmath
from slam_core.calibration import Calibration, CameraModel, EncoderParams, Extrinsic, LidarParams
from slam_core.errors import GeometryError, ParameterError

SensorKind = Literal["lidar", "fog", "stereo"]

_EXTRINSIC_TITLE = {
    "lidar": "Lidar sensor ({name}) extrinsic calibration parameter from vehicle",
    "fog": "FOG (Fiber Optic Gyro) extrinsic calibration parameter from vehicle",
    "stereo": "Stereo camera (based on left camera) extrinsic calibration parameter from vehicle",
}
_EXTRINSIC_LEGEND = (
    "RPY(roll/pitch/yaw = XYZ extrinsic, degree), R(rotation matrix), T(translation matrix"
)
# What follows the T line in each real file (the lidar file simply ends there).
_EXTRINSIC_TAIL = {
    "lidar": "",
    "fog": "\n* The sensor measurements are stored as [timestamp, delta roll, delta pitch, "
    "delta yaw] in radians.\n",
    "stereo": "\n",
}
_OPENCV_WRAP_MARGIN = 71  # OpenCV's YAML emitter wraps flow sequences past this column
_OPENCV_DATA_INDENT = " " * 7


def format_number(value: float, significant: int = 6) -> str:
    """Shortest of C's ``%.<significant>g`` (the real files' style) that reads back exactly.

    Falls back to Python's round-trip ``repr`` when ``%g`` would lose digits, so a written
    file always holds exactly the value the generator used.
    """
    value = float(value)
    if not np.isfinite(value):
        raise ParameterError(f"cannot write non-finite parameter {value}")
    if value == 0.0:
        return "0"  # also for -0.0
    text = f"{value:.{significant}g}"
    return text if float(text) == value else repr(value)


def _numbers(values: Sequence[float] | np.ndarray) -> str:
    return " ".join(format_number(v) for v in np.asarray(values, dtype=np.float64).ravel())


def rpy_deg(rotation: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in degrees of R = Rz(yaw) Ry(pitch) Rx(roll) ("XYZ extrinsic")."""
    pitch = fpmath.arcsin(np.clip(-rotation[2, 0], -1.0, 1.0))
    roll = fpmath.arctan2(rotation[2, 1], rotation[2, 2])
    yaw = fpmath.arctan2(rotation[1, 0], rotation[0, 0])
    return (float(np.rad2deg(roll)), float(np.rad2deg(pitch)), float(np.rad2deg(yaw)))


def encoder_text(encoder: EncoderParams) -> str:
    """Content of ``EncoderParameter.txt``."""
    return (
        "Encoder calibrated parameter\n"
        f"Encoder resolution: {format_number(encoder.resolution)}\n"
        f"Encoder left wheel diameter: {format_number(encoder.left_diameter)}\n"
        f"Encoder right wheel diameter: {format_number(encoder.right_diameter)}\n"
        f"Encoder wheel base: {format_number(encoder.wheel_base)}\n"
        "\n"
        "* The encoder data is stored as [timestamp, left count, right count].\n"
    )


def lidar_text(lidar: LidarParams) -> str:
    """Content of ``lidar_param.txt`` (angles in degrees, range in metres)."""
    return (
        f"FOV: {format_number(lidar.fov_deg)} (degree)\n"
        f"Start angle: {format_number(lidar.start_angle_deg)} (degree)\n"
        f"End angle: {format_number(lidar.end_angle_deg)} (degree)\n"
        f"Angular resolution: {format_number(lidar.angular_resolution_deg)} (degree)\n"
        f"Max range: {format_number(lidar.max_range)} (meter)\n"
        "\n"
        "* LiDAR rays with value 0.0 represent infinite range observations.\n"
    )


def extrinsic_text(
    extrinsic: Extrinsic,
    kind: SensorKind,
    rpy: Sequence[float] | None = None,
    lidar_name: str = "LMS511",
) -> str:
    """Content of ``Vehicle2Lidar.txt`` / ``Vehicle2FOG.txt`` / ``Vehicle2Stereo.txt``.

    ``extrinsic``: rotation (3, 3) and translation (3,) in metres, p_vehicle = R p + T.
    ``rpy``: the RPY line in degrees; computed from R when None (the real files carry
    their own rounding of it, so pass it to reproduce them exactly).
    """
    rotation = np.asarray(extrinsic.rotation, dtype=np.float64)
    translation = np.asarray(extrinsic.translation, dtype=np.float64)
    if rotation.shape != (3, 3) or translation.shape != (3,):
        raise GeometryError(
            f"extrinsic needs R (3, 3) and T (3,), got {rotation.shape} and {translation.shape}"
        )
    angles = rpy_deg(rotation) if rpy is None else tuple(rpy)
    if len(angles) != 3:
        raise GeometryError(f"rpy needs 3 angles, got {len(angles)}")
    legend = _EXTRINSIC_LEGEND + (", meter)" if kind == "fog" else ")")
    return (
        f"{_EXTRINSIC_TITLE[kind].format(name=lidar_name)}\n"
        f"{legend}\n"
        f"RPY: {_numbers(angles)}\n"
        f"R: {_numbers(rotation)} \n"
        f"T: {_numbers(translation)}\n"
        f"{_EXTRINSIC_TAIL[kind]}"
    )


def stereo_text(baseline_m: float) -> str:
    """Content of ``stereo_param.txt``: the baseline in mm, one CRLF-terminated line."""
    return f"Baseline of stereo cameras: {format_number(baseline_m * 1000.0, 15)} (mm)\r\n"


def _opencv_double(value: float) -> str:
    # OpenCV writes integral doubles as "1." and the rest with "%.16e".
    if float(value).is_integer() and abs(value) < 2**31:
        return f"{int(value)}."
    return f"{value:.16e}"


def _opencv_matrix(key: str, matrix: np.ndarray) -> list[str]:
    rows, cols = matrix.shape
    lines = [f"{key}: !!opencv-matrix", f"   rows: {rows}", f"   cols: {cols}", "   dt: d"]
    line = "   data: ["
    for index, value in enumerate(matrix.ravel()):
        text = _opencv_double(float(value))
        if index > 0:
            line += ","
        if index > 0 and len(line) + len(text) > _OPENCV_WRAP_MARGIN:
            lines.append(line)
            line = _OPENCV_DATA_INDENT + text
        else:
            line += " " + text
    lines.append(line + " ]")
    return lines


def camera_yaml_text(camera: CameraModel) -> str:
    """Content of ``left_camera.yaml`` / ``right_camera.yaml`` in OpenCV FileStorage YAML."""
    shapes = {
        "camera_matrix": (camera.camera_matrix, (3, 3)),
        "rectification_matrix": (camera.rectification, (3, 3)),
        "projection_matrix": (camera.projection, (3, 4)),
    }
    for key, (matrix, shape) in shapes.items():
        if np.shape(matrix) != shape:
            raise GeometryError(f"{key} must be {shape}, got {np.shape(matrix)}")
    name = camera.name if camera.name else '""'
    lines = [
        "%YAML:1.0",
        "---",
        f"image_width: {camera.width}",
        f"image_height: {camera.height}",
        f"camera_name: {name}",
        *_opencv_matrix("camera_matrix", np.asarray(camera.camera_matrix, dtype=np.float64)),
        f"distortion_model: {camera.distortion_model}",
        *_opencv_matrix(
            "distortion_coefficients", np.asarray(camera.distortion, dtype=np.float64)[None, :]
        ),
        *_opencv_matrix("rectification_matrix", np.asarray(camera.rectification, np.float64)),
        *_opencv_matrix("projection_matrix", np.asarray(camera.projection, dtype=np.float64)),
    ]
    return "\n".join(lines) + "\n"


def _write(path: Path, text: str) -> None:
    # newline="" keeps the CRLF of stereo_param.txt and LF elsewhere, on every platform.
    with path.open("w", encoding="utf-8", newline="") as handle:
        handle.write(text)


def write_param_dir(
    param_dir: Path,
    calibration: Calibration,
    rpy: dict[SensorKind, Sequence[float] | None] | None = None,
    lidar_name: str = "LMS511",
) -> list[Path]:
    """Write every parameter file of ``calibration`` into ``param_dir`` (created if needed).

    The stereo files (stereo_param.txt, Vehicle2Stereo.txt, both camera YAMLs) are written
    only when the calibration has the whole stereo rig. ``rpy`` optionally gives each
    extrinsic's RPY line in degrees. Returns the written paths.
    """
    param_dir.mkdir(parents=True, exist_ok=True)
    angles = rpy or {}
    files: dict[str, str] = {
        "EncoderParameter.txt": encoder_text(calibration.encoder),
        "lidar_param.txt": lidar_text(calibration.lidar),
        "Vehicle2Lidar.txt": extrinsic_text(
            calibration.vehicle_to_lidar, "lidar", angles.get("lidar"), lidar_name
        ),
        "Vehicle2FOG.txt": extrinsic_text(calibration.vehicle_to_fog, "fog", angles.get("fog")),
    }
    stereo = (
        calibration.vehicle_to_stereo,
        calibration.stereo_baseline_m,
        calibration.left_camera,
        calibration.right_camera,
    )
    if all(part is not None for part in stereo):
        to_stereo, baseline, left, right = stereo
        assert to_stereo is not None and baseline is not None  # narrowed for mypy
        assert left is not None and right is not None
        files["stereo_param.txt"] = stereo_text(baseline)
        files["Vehicle2Stereo.txt"] = extrinsic_text(to_stereo, "stereo", angles.get("stereo"))
        files["left_camera.yaml"] = camera_yaml_text(left)
        files["right_camera.yaml"] = camera_yaml_text(right)
    elif any(part is not None for part in stereo):
        raise ParameterError("stereo calibration is partial: give all of it or none")
    written = []
    for name, text in files.items():
        path = param_dir / name
        _write(path, text)
        written.append(path)
    return written
