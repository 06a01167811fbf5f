"""Parsers for the dataset's ``param/`` files.

Text files hold ``Key: value (unit)`` lines, description lines without a colon and
comment lines starting with ``*``; matrices are ``R: r11 ... r33`` and ``T: tx ty tz``.
Camera files are OpenCV FileStorage YAML, read with ``cv2.FileStorage`` because plain
YAML parsers refuse the ``%YAML:1.0`` / ``!!opencv-matrix`` dialect.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slam_core.calibration import (
    Calibration,
    CameraModel,
    EncoderParams,
    Extrinsic,
    LidarParams,
)
from slam_core.errors import DatasetError

_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?|[-+]?(?:inf|nan)", re.IGNORECASE)

PARAM_FILES = (
    "EncoderParameter.txt",
    "lidar_param.txt",
    "stereo_param.txt",
    "Vehicle2Lidar.txt",
    "Vehicle2FOG.txt",
    "Vehicle2Stereo.txt",
    "left_camera.yaml",
    "right_camera.yaml",
)
REQUIRED_PARAM_FILES = (
    "EncoderParameter.txt",
    "lidar_param.txt",
    "Vehicle2Lidar.txt",
    "Vehicle2FOG.txt",
)


@dataclass(frozen=True)
class KeyValue:
    """One ``Key: value`` line: the raw value text and its 1-based line number."""

    value: str
    line: int


def parse_key_values(text: str, file: str | Path) -> dict[str, KeyValue]:
    """Keys (lower-cased, spaces collapsed) to their value text, from a parameter file.

    Accepts LF and CRLF line ends and a UTF-8 byte-order mark.
    """
    entries: dict[str, KeyValue] = {}
    for number, raw in enumerate(text.lstrip("\ufeff").splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("*") or ":" not in line:
            continue
        key, _, value = line.partition(":")
        key = " ".join(key.split()).lower()
        if key in entries:
            raise DatasetError(f"key '{key}' appears twice", file=file, line=number)
        entries[key] = KeyValue(value.strip(), number)
    return entries


def _numbers(entry: KeyValue, key: str, file: str | Path) -> list[float]:
    # The unit in parentheses, e.g. "(degree)", is not part of the value.
    text = re.sub(r"\([^)]*\)", " ", entry.value)
    tokens = text.split()
    values: list[float] = []
    for token in tokens:
        if not _NUMBER.fullmatch(token):
            raise DatasetError(f"'{token}' is not a number", file=file, line=entry.line, field=key)
        value = float(token)
        if not math.isfinite(value):
            raise DatasetError(
                f"value {token} is not finite", file=file, line=entry.line, field=key
            )
        values.append(value)
    return values


def _get(entries: dict[str, KeyValue], key: str, file: str | Path, count: int = 1) -> list[float]:
    if key not in entries:
        raise DatasetError(f"missing key '{key}'", file=file)
    values = _numbers(entries[key], key, file)
    if len(values) != count:
        raise DatasetError(
            f"expected {count} number{'s' if count > 1 else ''}, found {len(values)}",
            file=file,
            line=entries[key].line,
            field=key,
        )
    return values


def _positive(value: float, key: str, file: str | Path, entries: dict[str, KeyValue]) -> float:
    if value <= 0:
        raise DatasetError(
            f"must be positive, got {value}", file=file, line=entries[key].line, field=key
        )
    return value


def _read_text(path: Path) -> str:
    if not path.is_file():
        raise DatasetError("missing parameter file", file=path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise DatasetError(f"not UTF-8 text ({exc.reason})", file=path) from exc
    if not text.strip():
        raise DatasetError("empty file", file=path)
    return text


def parse_encoder(text: str, file: str | Path = "EncoderParameter.txt") -> EncoderParams:
    """``EncoderParameter.txt``: resolution, wheel diameters and wheel base."""
    kv = parse_key_values(text, file)
    keys = (
        "encoder resolution",
        "encoder left wheel diameter",
        "encoder right wheel diameter",
        "encoder wheel base",
    )
    res, left, right, base = (_positive(_get(kv, k, file)[0], k, file, kv) for k in keys)
    return EncoderParams(resolution=res, left_diameter=left, right_diameter=right, wheel_base=base)


def parse_lidar(text: str, file: str | Path = "lidar_param.txt") -> LidarParams:
    """``lidar_param.txt``: FOV, start and end angle, angular resolution (deg), max range (m)."""
    kv = parse_key_values(text, file)
    fov = _get(kv, "fov", file)[0]
    start = _get(kv, "start angle", file)[0]
    end = _get(kv, "end angle", file)[0]
    step = _positive(_get(kv, "angular resolution", file)[0], "angular resolution", file, kv)
    max_range = _positive(_get(kv, "max range", file)[0], "max range", file, kv)
    if end <= start:
        raise DatasetError(
            f"end angle {end} must exceed start angle {start}",
            file=file,
            line=kv["end angle"].line,
            field="end angle",
        )
    return LidarParams(fov, start, end, step, max_range)


def parse_stereo_baseline(text: str, file: str | Path = "stereo_param.txt") -> float:
    """``stereo_param.txt``: the baseline, given in mm, returned in metres."""
    kv = parse_key_values(text, file)
    key = "baseline of stereo cameras"
    return _positive(_get(kv, key, file)[0], key, file, kv) / 1000.0


def parse_extrinsic(text: str, file: str | Path) -> Extrinsic:
    """``Vehicle2*.txt``: R (row-major 3x3) and T (m). R must be a proper rotation."""
    kv = parse_key_values(text, file)
    rotation = np.array(_get(kv, "r", file, 9), dtype=np.float64).reshape(3, 3)
    translation = np.array(_get(kv, "t", file, 3), dtype=np.float64)
    # Calibrated matrices carry ~1e-6 rounding; a wrong or transposed-garbage R does not.
    ortho = np.abs(rotation @ rotation.T - np.eye(3)).max()
    if ortho > 1e-3 or np.linalg.det(rotation) < 0:
        raise DatasetError(
            f"R is not a rotation matrix (|R R^T - I| = {ortho:.2g}, "
            f"det = {np.linalg.det(rotation):.3f})",
            file=file,
            line=kv["r"].line,
            field="R",
        )
    return Extrinsic(rotation=rotation, translation=translation)


def parse_camera(text: str, file: str | Path) -> CameraModel:
    """An OpenCV FileStorage YAML camera file (image size and the four matrices)."""
    import cv2

    try:
        storage = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    except Exception as exc:  # cv2 wraps its parse errors in SystemError
        cause = exc.__cause__ if exc.__cause__ is not None else exc
        match = re.search(r"\((\d+)\): (.*)", str(cause))
        line = int(match.group(1)) if match else None
        reason = match.group(2).strip() if match else str(cause).strip()
        raise DatasetError(f"not valid OpenCV YAML: {reason}", file=file, line=line) from exc

    def scalar(key: str) -> float:
        node = storage.getNode(key)
        if node.empty() or not node.isReal() and not node.isInt():
            raise DatasetError(f"missing or non-numeric key '{key}'", file=file)
        return float(node.real())

    def matrix(key: str, shape: tuple[int, int] | None) -> np.ndarray:
        node = storage.getNode(key)
        value = None if node.empty() else node.mat()
        if value is None:
            raise DatasetError(f"missing matrix '{key}'", file=file)
        value = np.asarray(value, dtype=np.float64)
        if shape is not None and value.shape != shape:
            raise DatasetError(f"'{key}' has shape {value.shape}, expected {shape}", file=file)
        if not np.all(np.isfinite(value)):
            raise DatasetError(f"'{key}' holds NaN or inf", file=file)
        return value

    width, height = int(scalar("image_width")), int(scalar("image_height"))
    if width <= 0 or height <= 0:
        raise DatasetError(f"image size {width} x {height} is not positive", file=file)
    name_node = storage.getNode("camera_name")
    model_node = storage.getNode("distortion_model")
    return CameraModel(
        width=width,
        height=height,
        camera_matrix=matrix("camera_matrix", (3, 3)),
        distortion=matrix("distortion_coefficients", None).ravel(),
        rectification=matrix("rectification_matrix", (3, 3)),
        projection=matrix("projection_matrix", (3, 4)),
        name=name_node.string() if not name_node.empty() else "",
        distortion_model=model_node.string() if not model_node.empty() else "plumb_bob",
    )


def read_calibration(param_dir: Path) -> Calibration:
    """Every parameter file of a dataset's ``param/`` folder.

    The encoder, lidar and the two Vehicle2Lidar / Vehicle2FOG files are required; the
    stereo files are optional as a set (no texture map without them), but a partial set is
    an error so a typo in one name does not silently disable texture mapping.
    """
    if not param_dir.is_dir():
        raise DatasetError("missing folder", file=param_dir)
    for name in REQUIRED_PARAM_FILES:
        if not (param_dir / name).is_file():
            raise DatasetError("missing parameter file", file=param_dir / name)

    def text(name: str) -> str:
        return _read_text(param_dir / name)

    stereo_names = (
        "stereo_param.txt",
        "Vehicle2Stereo.txt",
        "left_camera.yaml",
        "right_camera.yaml",
    )
    present = [n for n in stereo_names if (param_dir / n).is_file()]
    if present and len(present) != len(stereo_names):
        missing = [n for n in stereo_names if n not in present]
        raise DatasetError(
            f"stereo calibration incomplete: missing {', '.join(missing)}", file=param_dir
        )
    stereo = bool(present)
    return Calibration(
        encoder=parse_encoder(text("EncoderParameter.txt"), param_dir / "EncoderParameter.txt"),
        lidar=parse_lidar(text("lidar_param.txt"), param_dir / "lidar_param.txt"),
        vehicle_to_lidar=parse_extrinsic(
            text("Vehicle2Lidar.txt"), param_dir / "Vehicle2Lidar.txt"
        ),
        vehicle_to_fog=parse_extrinsic(text("Vehicle2FOG.txt"), param_dir / "Vehicle2FOG.txt"),
        vehicle_to_stereo=(
            parse_extrinsic(text("Vehicle2Stereo.txt"), param_dir / "Vehicle2Stereo.txt")
            if stereo
            else None
        ),
        stereo_baseline_m=(
            parse_stereo_baseline(text("stereo_param.txt"), param_dir / "stereo_param.txt")
            if stereo
            else None
        ),
        left_camera=(
            parse_camera(text("left_camera.yaml"), param_dir / "left_camera.yaml")
            if stereo
            else None
        ),
        right_camera=(
            parse_camera(text("right_camera.yaml"), param_dir / "right_camera.yaml")
            if stereo
            else None
        ),
    )
