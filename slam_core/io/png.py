"""A PNG reader for the stereo cameras' raw Bayer images: 8-bit greyscale, not interlaced.

The texture stage reads two such images per pair, and decoding them was its largest cost
beside the stereo matcher (session 5: ~19 % of it). libdeflate inflates these streams in
about half the time of the zlib inside OpenCV's libpng (bench/RESULTS.md, session 8), and
undoing the rows' filters is one compiled pass. The pixels are those libpng gives (the
tests compare them on images of every filter type). Any other kind of PNG (colour, 16-bit,
palette, interlaced) and any damaged file go to OpenCV, so what a file yields, or the error
it raises, does not depend on which path read it.
"""

from __future__ import annotations

import struct
from pathlib import Path

import cv2
import deflate
import numpy as np
from numba import njit

from slam_core.errors import DatasetError

_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# IHDR: width, height, bit depth, colour type, compression, filter, interlace.
_IHDR = struct.Struct(">IIBBBBB")
_CHUNK = struct.Struct(">I4s")
_GREY8 = (8, 0, 0, 0, 0)  # 8-bit, greyscale, deflate, adaptive filtering, no interlace


def read_gray8(path: Path) -> np.ndarray:
    """(H, W) uint8 pixels of a one-channel 8-bit PNG, else what ``cv2.imread`` reads
    unchanged (any shape: the caller checks it); a DatasetError naming the file when it
    is not a readable image."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DatasetError("not a readable PNG image", file=path) from exc
    image = decode_gray8(data)
    if image is None:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise DatasetError("not a readable PNG image", file=path)
    return image


def decode_gray8(data: bytes) -> np.ndarray | None:
    """(H, W) uint8 pixels of PNG ``data`` when it is a sound 8-bit greyscale non-interlaced
    image; None for any other kind and for any damage (a chunk's checksum, a stream that
    does not inflate to exactly its rows, an unknown row filter): libpng decides those."""
    chunks = _chunks(data) if data.startswith(_SIGNATURE) else None
    if chunks is None:
        return None
    width, height, stream = chunks
    size = height * (width + 1)  # each row: its filter byte, then the pixels
    try:
        rows = deflate.zlib_decompress(stream, size)
    except deflate.DeflateError:
        return None
    if len(rows) != size:
        return None
    image = np.empty((height, width), np.uint8)
    ok = _unfilter(np.frombuffer(rows, np.uint8).reshape(height, width + 1), image)
    return image if ok else None


def _chunks(data: bytes) -> tuple[int, int, bytes | memoryview] | None:
    """Width, height and the IDAT stream of a sound greyscale 8-bit image (the header's and
    the data chunks' checksums checked, as libpng does), else None."""
    width = height = 0
    idat: list[memoryview] = []
    view = memoryview(data)  # slices without copies
    pos = len(_SIGNATURE)
    while pos + _CHUNK.size <= len(data):
        length, kind = _CHUNK.unpack_from(data, pos)
        end = pos + 12 + length
        if end > len(data):
            return None
        body = view[pos + 4 : end - 4]  # the type and the data: what the checksum covers
        if kind in (b"IHDR", b"IDAT") and deflate.crc32(body) != int.from_bytes(
            view[end - 4 : end], "big"
        ):
            return None
        if kind == b"IHDR":
            width, height, *form = _IHDR.unpack_from(data, pos + 8)
            if tuple(form) != _GREY8:
                return None
        elif kind == b"IDAT":
            idat.append(body[4:])
        elif kind == b"IEND":
            break
        pos = end
    if width == 0 or height == 0 or not idat:
        return None
    return width, height, idat[0] if len(idat) == 1 else b"".join(idat)


@njit(cache=True, nogil=True)
def _unfilter(rows: np.ndarray, out: np.ndarray) -> bool:
    """Undo PNG's per-row filters (one byte per pixel) from ``rows`` (H, W + 1) uint8, each
    its filter type then the filtered bytes, into ``out`` (H, W) uint8; False at a row of an
    unknown filter type. One loop per type: a test of the type per pixel cost more than
    the sums."""
    height, width = out.shape
    zero = np.zeros(width, np.uint8)
    for r in range(height):
        kind, line, row = rows[r, 0], rows[r, 1:], out[r]
        up = out[r - 1] if r > 0 else zero
        if kind == 0:
            row[:] = line
        elif kind == 1:  # Sub: the pixel to the left
            left = np.uint8(0)
            for c in range(width):
                left = np.uint8(line[c] + left)
                row[c] = left
        elif kind == 2:  # Up
            for c in range(width):
                row[c] = np.uint8(line[c] + up[c])
        elif kind == 3:  # Average of left and up
            left = np.uint8(0)
            for c in range(width):
                left = np.uint8(line[c] + ((np.int32(left) + np.int32(up[c])) >> 1))
                row[c] = left
        elif kind == 4:  # Paeth
            for c in range(width):
                a = np.int32(row[c - 1]) if c > 0 else np.int32(0)
                b = np.int32(up[c])
                d = np.int32(up[c - 1]) if c > 0 else np.int32(0)
                pa, pb, pc = abs(b - d), abs(a - d), abs(a + b - 2 * d)
                pred = a if pa <= pb and pa <= pc else (b if pb <= pc else d)
                row[c] = np.uint8(np.int32(line[c]) + pred)
        else:
            return False
    return True
