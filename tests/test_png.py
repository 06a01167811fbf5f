from __future__ import annotations

import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from shared_paths import SHARED

from slam_core.errors import DatasetError
from slam_core.io.png import decode_gray8, read_gray8


def _paeth(a: int, b: int, c: int) -> int:
    p = a + b - c
    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
    return a if pa <= pb and pa <= pc else (b if pb <= pc else c)


def _filtered(image: np.ndarray, kinds: list[int]) -> bytes:
    """The PNG scanlines of an (H, W) uint8 image, row r filtered with kinds[r] (the
    specification's predictors, written out plainly)."""
    out = bytearray()
    img = image.astype(np.int64)
    for r, kind in enumerate(kinds):
        out.append(kind)
        for c in range(img.shape[1]):
            a = int(img[r, c - 1]) if c else 0
            b = int(img[r - 1, c]) if r else 0
            d = int(img[r - 1, c - 1]) if r and c else 0
            pred = [0, a, b, (a + b) // 2, _paeth(a, b, d), 0][kind]  # 5: not a PNG filter
            out.append((int(img[r, c]) - pred) % 256)
    return bytes(out)


def _chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def _png(image: np.ndarray, kinds: list[int], idat_size: int = 97) -> bytes:
    """A greyscale 8-bit PNG with the given row filters, its data split over several
    IDAT chunks."""
    h, w = image.shape
    stream = zlib.compress(_filtered(image, kinds))
    idats = [stream[i : i + idat_size] for i in range(0, len(stream), idat_size)]
    return (
        b"\x89PNG\r\n\x1a\n"
        + _chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0))
        + b"".join(_chunk(b"IDAT", part) for part in idats)
        + _chunk(b"IEND", b"")
    )


def _opencv(data: bytes) -> np.ndarray | None:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)


@pytest.mark.parametrize("kind", [0, 1, 2, 3, 4])
def test_every_row_filter_gives_libpngs_pixels(kind: int) -> None:
    rng = np.random.default_rng(kind)
    smooth = np.add.outer(np.arange(23) * 7, np.arange(41) * 3) % 256
    for image in (rng.integers(0, 256, (23, 41)), smooth + rng.integers(0, 9, (23, 41))):
        image = image.astype(np.uint8)
        data = _png(image, [kind] * image.shape[0])
        assert np.array_equal(decode_gray8(data), image)
        assert np.array_equal(_opencv(data), image)


def test_mixed_filters_and_opencvs_own_files_decode_alike() -> None:
    rng = np.random.default_rng(7)
    image = rng.integers(0, 256, (60, 33)).astype(np.uint8)
    kinds = rng.integers(0, 5, image.shape[0]).tolist()
    assert np.array_equal(decode_gray8(_png(image, kinds)), image)
    # libpng's encoder picks a filter per row; every compression level
    smooth = (np.add.outer(np.arange(50), np.arange(70) * 2) + rng.integers(0, 20, (50, 70))) % 256
    for level in range(10):
        ok, buf = cv2.imencode(
            ".png", smooth.astype(np.uint8), [cv2.IMWRITE_PNG_COMPRESSION, level]
        )
        assert ok
        assert np.array_equal(decode_gray8(buf.tobytes()), smooth)


def test_other_kinds_of_png_are_left_to_opencv(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    for image in (
        rng.integers(0, 256, (9, 11, 3)).astype(np.uint8),
        rng.integers(0, 65536, (9, 11)).astype(np.uint16),
    ):
        path = tmp_path / "other.png"
        cv2.imwrite(str(path), image)
        assert decode_gray8(path.read_bytes()) is None
        assert np.array_equal(read_gray8(path), image)


def test_damaged_files_are_judged_by_opencv(tmp_path: Path) -> None:
    image = np.random.default_rng(5).integers(0, 256, (30, 40)).astype(np.uint8)
    data = _png(image, [1] * 30)
    idat = data.index(b"IDAT")
    flipped = bytearray(data)
    flipped[idat + 10] ^= 0xFF  # a data byte: its chunk's checksum fails
    unknown_filter = _png(image, [1] * 29 + [5])
    for damaged in (bytes(flipped), data[: len(data) // 2], unknown_filter, data[:20]):
        assert decode_gray8(damaged) is None
        path = tmp_path / "damaged.png"
        path.write_bytes(damaged)
        expected = _opencv(damaged)
        if expected is None:
            with pytest.raises(DatasetError, match="not a readable PNG image"):
                read_gray8(path)
        else:
            assert np.array_equal(read_gray8(path), expected)
    with pytest.raises(DatasetError, match="not a readable PNG image"):
        read_gray8(tmp_path / "missing.png")


def test_the_real_camera_images_decode_as_opencv_reads_them() -> None:
    for path in sorted((SHARED / "data" / "kaist" / "stereo_sample").glob("*.png")):
        ours = decode_gray8(path.read_bytes())
        assert ours is not None and ours.shape == (560, 1280)
        assert np.array_equal(ours, cv2.imread(str(path), cv2.IMREAD_UNCHANGED))
