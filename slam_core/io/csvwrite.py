"""Fast CSV text for the sensor files: int64 stamps, then fixed-point decimal columns.

``np.savetxt`` formats one Python float at a time (minutes for a 600 s lidar file); here
values are scaled to integers in numpy and a compiled kernel prints the digits, in
parallel over rows (lengths first, then each row into its own slice of one buffer).
Trailing zeros of the fraction are dropped but one digit kept: 12.340 -> "12.34",
0 -> "0.0", as Python's ``repr`` would print those values.
"""

from __future__ import annotations

from typing import BinaryIO

import numba as nb
import numpy as np

from slam_core.errors import GeometryError


@nb.njit(cache=True, inline="always")
def _digits(v: int) -> int:
    n = 1
    while v >= 10:
        v //= 10
        n += 1
    return n


@nb.njit(cache=True, inline="always")
def _field_len(v: int, decimals: int, scale: int) -> int:
    neg = 1 if v < 0 else 0
    a = -v if v < 0 else v
    if decimals == 0:
        return neg + _digits(a)
    whole, frac = a // scale, a % scale
    n_frac = decimals
    if frac == 0:
        n_frac = 1
    else:
        while frac % 10 == 0:
            frac //= 10
            n_frac -= 1
    return neg + _digits(whole) + 1 + n_frac


@nb.njit(cache=True, inline="always")
def _put_int(buf: np.ndarray, pos: int, a: int) -> int:
    n = _digits(a)
    for k in range(n - 1, -1, -1):
        buf[pos + k] = 48 + a % 10
        a //= 10
    return pos + n


@nb.njit(cache=True, inline="always")
def _put_field(buf: np.ndarray, pos: int, v: int, decimals: int, scale: int) -> int:
    if v < 0:
        buf[pos] = 45  # '-'
        pos += 1
        v = -v
    if decimals == 0:
        return _put_int(buf, pos, v)
    whole, frac = v // scale, v % scale
    pos = _put_int(buf, pos, whole)
    buf[pos] = 46  # '.'
    pos += 1
    if frac == 0:
        buf[pos] = 48
        return pos + 1
    n_frac = decimals
    while frac % 10 == 0:
        frac //= 10
        n_frac -= 1
    for k in range(n_frac - 1, -1, -1):
        buf[pos + k] = 48 + frac % 10
        frac //= 10
    return pos + n_frac


@nb.njit(cache=True, parallel=True)
def _format(stamps: np.ndarray, values: np.ndarray, decimals: int) -> np.ndarray:
    n, c = values.shape
    scale = 10**decimals
    lengths = np.empty(n + 1, np.int64)
    lengths[0] = 0
    for i in nb.prange(n):
        total = _field_len(stamps[i], 0, 1) + c + 1  # commas and the newline
        for j in range(c):
            total += _field_len(values[i, j], decimals, scale)
        lengths[i + 1] = total
    offsets = np.cumsum(lengths)
    buf = np.empty(offsets[-1], np.uint8)
    for i in nb.prange(n):
        pos = _put_field(buf, offsets[i], stamps[i], 0, 1)
        for j in range(c):
            buf[pos] = 44  # ','
            pos = _put_field(buf, pos + 1, values[i, j], decimals, scale)
        buf[pos] = 10  # '\n'
    return buf


def csv_bytes(stamps: np.ndarray, values: np.ndarray, decimals: int) -> np.ndarray:
    """(n_bytes,) uint8 CSV text: one row per stamp, ``stamp,v_0,...,v_{C-1}\\n``.

    ``stamps``: (N,) int64; ``values``: (N, C) numbers, printed rounded to ``decimals``
    places (0 prints integers). |value| * 10**decimals must fit in int64.
    """
    stamps = np.ascontiguousarray(stamps, dtype=np.int64)
    if values.ndim != 2 or values.shape[0] != stamps.shape[0]:
        raise GeometryError(f"values must be (N, C) with N = {stamps.shape[0]}, got {values.shape}")
    if not 0 <= decimals <= 15:
        raise GeometryError(f"decimals must be in [0, 15], got {decimals}")
    if values.dtype.kind in "iu":
        if decimals != 0:
            raise GeometryError("integer columns print with decimals = 0")
        scaled = np.ascontiguousarray(values, dtype=np.int64)
    else:
        if not np.all(np.isfinite(values)):
            raise GeometryError("cannot write NaN or inf to a sensor CSV")
        scaled = np.rint(np.asarray(values, dtype=np.float64) * 10.0**decimals).astype(np.int64)
    return _format(stamps, scaled, decimals)


def write_csv_rows(handle: BinaryIO, stamps: np.ndarray, values: np.ndarray, decimals: int) -> int:
    """Append rows to an open binary file (see :func:`csv_bytes`); returns bytes written."""
    buf = csv_bytes(stamps, values, decimals)
    handle.write(buf.data)
    return int(buf.shape[0])
