"""TUM trajectory files: ``t x y z qx qy qz qw`` per line, t in seconds.

Stamps are written and read as exact decimal nanoseconds (never through float64
seconds, which would lose ~256 ns at UNIX epochs).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv

from slam_core.errors import DatasetError
from slam_core.trajectory import Trajectory


def ns_to_seconds_text(t_ns: np.ndarray) -> list[str]:
    """Exact ``seconds.nanoseconds`` strings of int64 stamps."""
    return [f"{int(t) // 1_000_000_000}.{int(t) % 1_000_000_000:09d}" for t in t_ns]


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
    lines = [
        f"{s} {x:.6f} {y:.6f} {zz:.6f} 0 0 {qz:.9f} {qw:.9f}\n"
        for s, x, y, zz, qz, qw in zip(
            stamps,
            trajectory.poses[:, 0],
            trajectory.poses[:, 1],
            zs,
            np.sin(half),
            np.cos(half),
            strict=True,
        )
    ]
    path.write_text("".join(lines))


# The form ``write_tum`` and most tools write: unsigned decimal seconds with at most 9
# decimals and 7 numbers, one space apart. Anything else goes through the line reader.
_PLAIN_STAMP = r"^[0-9]{1,10}(\.[0-9]{1,9})?$"
_MAX_WHOLE_SECONDS = (2**63 - 1) // 1_000_000_000 - 1


def _read_plain(path: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """(N,) int64 ns stamps and (N, 7) values of a file in the plain form, parsed in bulk
    (pyarrow); None when the file is in any other form, so the line reader decides."""
    names = [f"c{i}" for i in range(8)]
    types = {name: pa.float64() for name in names[1:]} | {"c0": pa.string()}
    try:
        table = pacsv.read_csv(
            path,
            read_options=pacsv.ReadOptions(column_names=names),
            parse_options=pacsv.ParseOptions(delimiter=" "),
            convert_options=pacsv.ConvertOptions(column_types=types, null_values=[""]),
        )
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        return None
    if table.num_rows == 0 or any(column.null_count for column in table.columns):
        return None
    text = table.column("c0")
    if not pc.all(pc.match_substring_regex(text, _PLAIN_STAMP)).as_py():
        return None
    # "12" has no fraction: read as "12.0", so every stamp splits in two.
    whole_only = pc.binary_join_element_wise(text, "0", ".")
    dotted = pc.if_else(pc.match_substring(text, "."), text, whole_only)
    parts = pc.split_pattern(dotted, ".", max_splits=1)
    whole = pc.list_element(parts, 0).cast(pa.int64()).to_numpy()
    if whole.max() > _MAX_WHOLE_SECONDS:
        return None
    fraction = pc.utf8_rpad(pc.list_element(parts, 1), 9, padding="0")
    nanos = fraction.cast(pa.int64()).to_numpy()
    values = np.column_stack([table.column(n).to_numpy() for n in names[1:]])
    return whole * 1_000_000_000 + nanos, values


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
    yaw = np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    poses = np.column_stack([values[:, 0], values[:, 1], np.unwrap(yaw)])
    return Trajectory(t_ns=t_ns, poses=poses)
