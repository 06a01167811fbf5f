"""TUM trajectory files: ``t x y z qx qy qz qw`` per line, t in seconds.

Stamps are written and read as exact decimal nanoseconds (never through float64
seconds, which would lose ~256 ns at UNIX epochs).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv

from slam_core import fpmath
from slam_core.errors import DatasetError
from slam_core.io.sensors import numeric_numpy
from slam_core.trajectory import Trajectory


def ns_to_seconds_text(t_ns: np.ndarray) -> list[str]:
    """Exact ``seconds.nanoseconds`` strings of int64 stamps."""
    stamps = np.asarray(t_ns, dtype=np.int64).tolist()
    return [f"{t // 1_000_000_000}.{t % 1_000_000_000:09d}" for t in stamps]


def seconds_text_to_ns(text: str) -> int:
    """Inverse of :func:`ns_to_seconds_text`, also for fewer decimals or exponent form."""
    if "e" in text.lower():
        return round(float(text) * 1e9)
    whole, _, frac = text.partition(".")
    sign = -1 if whole.startswith("-") else 1
    frac = (frac + "000000000")[:9]
    return sign * (abs(int(whole or "0")) * 1_000_000_000 + int(frac))


def write_tum(path: Path, trajectory: Trajectory, z: np.ndarray | None = None) -> None:
    """Write a planar trajectory; the yaw becomes a quaternion about z."""
    half = trajectory.yaw / 2.0
    zs = np.zeros(len(trajectory)) if z is None else z
    stamps = ns_to_seconds_text(trajectory.t_ns)
    # Columns as lists: Python floats format about twice as fast as numpy scalars, the same.
    columns = (trajectory.poses[:, 0], trajectory.poses[:, 1], zs, np.sin(half), np.cos(half))
    lines = [
        f"{s} {x:.6f} {y:.6f} {zz:.6f} 0 0 {qz:.9f} {qw:.9f}\n"
        for s, x, y, zz, qz, qw in zip(
            stamps, *(np.asarray(c).tolist() for c in columns), strict=True
        )
    ]
    path.write_text("".join(lines))


# The form ``write_tum`` writes: fixed-point numbers (no exponents, signs other than
# minus, comments or commas), one space apart. Anything else goes to the line reader.
_PLAIN_BYTES = b"0123456789.- \r\n"
# Stamps as exact decimals of 9 places: their 128-bit unscaled integers are nanoseconds.
_STAMP_TYPE = pa.decimal128(19, 9)


def _read_plain(path: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """(N,) int64 ns stamps and (N, 7) values of a file in the plain form, parsed in bulk
    (pyarrow); None when the file is in any other form, so the line reader decides."""
    data = path.read_bytes()
    if not data or data.translate(None, _PLAIN_BYTES):
        return None
    names = [f"c{i}" for i in range(8)]
    types = {name: pa.float64() for name in names[1:]} | {"c0": _STAMP_TYPE}
    try:
        table = pacsv.read_csv(
            pa.BufferReader(data),
            read_options=pacsv.ReadOptions(column_names=names),
            parse_options=pacsv.ParseOptions(delimiter=" "),
            convert_options=pacsv.ConvertOptions(column_types=types, null_values=[""]),
        )
    except (pa.ArrowInvalid, pa.ArrowTypeError):  # e.g. a stamp with 10 decimals
        return None
    if table.num_rows == 0 or any(column.null_count for column in table.columns):
        return None
    words = np.concatenate(
        [
            np.frombuffer(c.buffers()[1], np.int64, count=2 * len(c), offset=16 * c.offset)
            for c in table.column("c0").chunks
        ]
    ).reshape(-1, 2)
    low, high = words[:, 0], words[:, 1]  # little-endian halves of the 128-bit integers
    if np.any(high != 0) or np.any(low < 0):  # negative, or past int64 nanoseconds
        return None
    values = np.column_stack([numeric_numpy(table.column(n)) for n in names[1:]])
    return low.copy(), values


def _read_lines(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Stamps and values line by line: comments, blank lines, commas, exponents, and an
    error naming the first bad line."""
    stamps: list[int] = []
    rows: list[tuple[float, ...]] = []
    for number, raw in enumerate(path.read_text().splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        cells = line.replace(",", " ").split()
        if len(cells) != 8:
            raise DatasetError(f"expected 8 values, found {len(cells)}", file=path, line=number)
        try:
            stamps.append(seconds_text_to_ns(cells[0]))
            rows.append(tuple(float(c) for c in cells[1:]))
        except ValueError as exc:
            raise DatasetError(f"not a number ({exc})", file=path, line=number) from exc
    if not rows:
        raise DatasetError("no poses", file=path)
    return np.array(stamps, dtype=np.int64), np.array(rows)


def read_tum(path: Path) -> Trajectory:
    """Read a TUM file into a planar trajectory (yaw from the quaternion, unwrapped).

    Comment lines (``#``) and blank lines are skipped; anything else malformed is an error
    naming the line.
    """
    if not path.is_file():
        raise DatasetError("missing trajectory file", file=path)
    plain = _read_plain(path)
    t_ns, values = plain if plain is not None else _read_lines(path)
    if not np.all(np.isfinite(values)):
        raise DatasetError("NaN or inf value", file=path)
    if np.any(np.diff(t_ns) <= 0):
        index = int(np.flatnonzero(np.diff(t_ns) <= 0)[0]) + 1
        raise DatasetError(f"timestamp {t_ns[index]} ns does not increase", file=path)
    qx, qy, qz, qw = values[:, 3], values[:, 4], values[:, 5], values[:, 6]
    yaw = fpmath.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    poses = np.column_stack([values[:, 0], values[:, 1], np.unwrap(yaw)])
    return Trajectory(t_ns=t_ns, poses=poses)
