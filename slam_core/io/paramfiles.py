"""Parsers for the dataset's ``param/`` files.

Text files hold ``Key: value (unit)`` lines, description lines without a colon and
comment lines starting with ``*``; matrices are ``R: r11 ... r33`` and ``T: tx ty tz``.
Camera files are OpenCV FileStorage YAML, read with ``cv2.FileStorage`` because plain
YAML parsers refuse the ``%YAML:1.0`` / ``!!opencv-matrix`` dialect.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import cv2
import numpy as np

from slam_core.calibration import (
    Calibration,
    CameraModel,
    EncoderParams,
    Extrinsic,
    LidarParams,
)
from slam_core.errors import DatasetError

_T = TypeVar("_T")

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
    if path.stat().st_size > MAX_PARAM_FILE_BYTES:
        raise DatasetError(f"larger than {MAX_PARAM_FILE_BYTES} bytes", file=path)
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


MAX_PARAM_FILE_BYTES = 1 << 20
# The largest matrix a camera file holds is the 3 x 4 projection (distortion: up to 14).
MAX_CAMERA_MATRIX_CELLS = 64


def _opencv_reason(exc: Exception) -> tuple[int | None, str]:
    """The YAML line (when OpenCV names one) and a one-line reason without source paths."""
    cause = str(exc.__cause__ if exc.__cause__ is not None else exc)
    match = re.search(r"\((\d+)\): (.*)", cause)
    line = int(match.group(1)) if match else None
    first = match.group(2) if match else (cause.strip().splitlines() or [""])[0]
    # cv2.error: "OpenCV(v) path:line: error: (-215:Assertion failed) what in function f"
    opencv = re.search(r"error: \(([^)]*)\) (.*?)(?: in function .*)?$", first)
    if opencv:
        first = f"{opencv.group(2)} ({opencv.group(1)})"
    return line, first.strip()[:200] or type(exc).__name__


class _CameraFile:
    """``cv2.FileStorage`` behind one guard: whatever OpenCV raises on a malformed file
    (``cv2.error``, ``SystemError``, an allocation failure) becomes a DatasetError naming
    the file and the key, and matrix sizes are checked before OpenCV allocates them.
    """

    def __init__(self, text: str, file: str | Path) -> None:
        self.file = file
        with self._guard(None):
            self.storage = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)

    @contextmanager
    def _guard(self, key: str | None) -> Iterator[None]:
        try:
            yield
        except DatasetError:
            raise
        except Exception as exc:  # OpenCV's error types differ by build and call
            line, reason = _opencv_reason(exc)
            if key is None:
                raise DatasetError(
                    f"not valid OpenCV YAML: {reason}", file=self.file, line=line
                ) from exc
            raise DatasetError(
                f"cannot read key '{key}': {reason}", file=self.file, field=key
            ) from exc

    def scalar(self, key: str) -> float:
        with self._guard(key):
            node = self.storage.getNode(key)
            if node.empty() or not node.isReal() and not node.isInt():
                raise DatasetError(f"missing or non-numeric key '{key}'", file=self.file, field=key)
            value = float(node.real())
        if not math.isfinite(value):
            raise DatasetError(f"'{key}' is not finite", file=self.file, field=key)
        return value

    def text(self, key: str, default: str) -> str:
        with self._guard(key):
            node = self.storage.getNode(key)
            if node.empty():
                return default
            if not node.isString():
                raise DatasetError(f"'{key}' is not a string", file=self.file, field=key)
            return str(node.string())

    def matrix(self, key: str, shape: tuple[int, int] | None) -> np.ndarray:
        with self._guard(key):
            node = self.storage.getNode(key)
            if node.empty() or not node.isMap():
                raise DatasetError(f"missing matrix '{key}'", file=self.file, field=key)
            rows, cols = node.getNode("rows"), node.getNode("cols")
            if not (rows.isInt() and cols.isInt()):
                raise DatasetError(
                    f"'{key}' has no integer rows and cols", file=self.file, field=key
                )
            n_rows, n_cols = int(rows.real()), int(cols.real())
            if not (n_rows > 0 and n_cols > 0 and n_rows * n_cols <= MAX_CAMERA_MATRIX_CELLS):
                raise DatasetError(
                    f"'{key}' declares {n_rows} x {n_cols} cells; a camera matrix has at most "
                    f"{MAX_CAMERA_MATRIX_CELLS}",
                    file=self.file,
                    field=key,
                )
            value = node.mat()
        if value is None:
            raise DatasetError(f"missing matrix '{key}'", file=self.file, field=key)
        value = np.asarray(value, dtype=np.float64)
        if shape is not None and value.shape != shape:
            raise DatasetError(
                f"'{key}' has shape {value.shape}, expected {shape}", file=self.file, field=key
            )
        if not np.all(np.isfinite(value)):
            raise DatasetError(f"'{key}' holds NaN or inf", file=self.file, field=key)
        return value


def parse_camera(text: str, file: str | Path) -> CameraModel:
    """An OpenCV FileStorage YAML camera file (image size and the four matrices)."""
    camera = _CameraFile(text, file)
    width, height = camera.scalar("image_width"), camera.scalar("image_height")
    if not (0 < width <= 100_000 and 0 < height <= 100_000) or width % 1 or height % 1:
        raise DatasetError(
            f"image size {width:g} x {height:g} is not a positive whole size", file=file
        )
    return CameraModel(
        width=int(width),
        height=int(height),
        camera_matrix=camera.matrix("camera_matrix", (3, 3)),
        distortion=camera.matrix("distortion_coefficients", None).ravel(),
        rectification=camera.matrix("rectification_matrix", (3, 3)),
        projection=camera.matrix("projection_matrix", (3, 4)),
        name=camera.text("camera_name", ""),
        distortion_model=camera.text("distortion_model", "plumb_bob"),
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

    def parsed(name: str, parse: Callable[[str, Path], _T]) -> _T:
        return parse(_read_text(param_dir / name), param_dir / name)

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
        encoder=parsed("EncoderParameter.txt", parse_encoder),
        lidar=parsed("lidar_param.txt", parse_lidar),
        vehicle_to_lidar=parsed("Vehicle2Lidar.txt", parse_extrinsic),
        vehicle_to_fog=parsed("Vehicle2FOG.txt", parse_extrinsic),
        vehicle_to_stereo=parsed("Vehicle2Stereo.txt", parse_extrinsic) if stereo else None,
        stereo_baseline_m=parsed("stereo_param.txt", parse_stereo_baseline) if stereo else None,
        left_camera=parsed("left_camera.yaml", parse_camera) if stereo else None,
        right_camera=parsed("right_camera.yaml", parse_camera) if stereo else None,
    )
