"""The one unpacker: every class of broken or hostile archive is an ArchiveError, and a
refusal leaves nothing behind."""

from __future__ import annotations

import gzip
import io
import struct
import tarfile
import zipfile
from pathlib import Path

import pytest

from slam_core.errors import ArchiveError, DatasetError
from slam_core.io.archive import sniff_format, unpack_archive
from slam_core.io.paramfiles import parse_camera


def _zip(entries: list[tuple[str, bytes]]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in entries:
            zf.writestr(name, data)
    return buf.getvalue()


def _tgz(entries: list[tuple[str, bytes | None]]) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        for name, data in entries:
            info = tarfile.TarInfo(name)
            if data is None:
                info.type = tarfile.DIRTYPE
                tf.addfile(info)
            else:
                info.size = len(data)
                tf.addfile(info, io.BytesIO(data))
    return buf.getvalue()


def _patch_zip(blob: bytes, local: int, central: int, value: int, mask: bool = False) -> bytes:
    raw = bytearray(blob)
    for sig, offset in ((b"PK\x03\x04", local), (b"PK\x01\x02", central)):
        at = raw.find(sig)
        (old,) = struct.unpack_from("<H", raw, at + offset)
        struct.pack_into("<H", raw, at + offset, (old | value) if mask else value)
    return bytes(raw)


GOOD_ZIP = _zip([("d/a.txt", b"hello " * 200), ("d/b.txt", b"world")])
GOOD_TGZ = _tgz([("d/a.txt", b"hello " * 200), ("d/b.txt", b"world")])


@pytest.mark.parametrize(
    ("blob", "pattern"),
    [
        (GOOD_TGZ[:-1], "corrupt or truncated"),
        (GOOD_TGZ[:-8], "corrupt or truncated"),
        (GOOD_TGZ + b"garbage", "corrupt or truncated|after the end"),
        (GOOD_TGZ + gzip.compress(b"x" * 600), "after the end"),
        (GOOD_ZIP[:-1], "corrupt or truncated"),
        (GOOD_ZIP + b"garbage", "after the end of the zip"),
        (_patch_zip(GOOD_ZIP, 8, 10, 99), "compression method 99"),
        (_patch_zip(GOOD_ZIP, 8, 10, 9), "compression method 9"),
        (_patch_zip(GOOD_ZIP, 6, 8, 0x1, mask=True), "encrypted"),
        (_zip([("d/" + "a" * 300, b"x")]), "over 255 bytes"),
        (_zip([("d/" + "/".join(["b" * 99] * 43), b"x")]), "over 1024 bytes"),
        (_zip([("d/x", b"1"), ("d/x/y", b"2")]), "which is a file"),
        (_zip([("d/x/", b""), ("d/x", b"2")]), "appears twice"),
        (_tgz([("d/x", b"1"), ("d/x", None)]), "appears twice"),
        (_zip([("d/a\nb", b"x")]), "control character"),
        (_zip([("C:/evil.txt", b"x")]), "absolute path"),
        (b"PK\x03\x04" + b"\0" * 40, "corrupt or truncated"),
    ],
    ids=[
        "tgz-cut-1",
        "tgz-cut-8",
        "tgz-garbage",
        "tgz-second-member",
        "zip-cut-1",
        "zip-garbage",
        "zip-method-99",
        "zip-method-9",
        "zip-encrypted",
        "long-component",
        "long-path",
        "file-then-dir",
        "dir-then-file",
        "tar-file-then-dir",
        "control-char",
        "drive-letter",
        "zip-signature-only",
    ],
)
def test_broken_archives_are_refused_and_leave_nothing(
    tmp_path: Path, blob: bytes, pattern: str
) -> None:
    archive = tmp_path / "a.bin"
    archive.write_bytes(blob)
    with pytest.raises(ArchiveError, match=pattern) as caught:
        unpack_archive(archive, tmp_path / "out")
    assert isinstance(caught.value, DatasetError)
    assert not (tmp_path / "out").exists()


def test_huge_tar_header_is_refused_without_reading_it(tmp_path: Path) -> None:
    info = tarfile.TarInfo("pax")
    info.type = tarfile.XHDTYPE
    info.size = 64 << 20
    archive = tmp_path / "h.tar.gz"
    archive.write_bytes(gzip.compress(info.tobuf(tarfile.GNU_FORMAT) + b"\0" * (64 << 20), 1))
    with pytest.raises(ArchiveError, match="tar header over"):
        unpack_archive(archive, tmp_path / "out")


def test_good_archives_unpack_to_their_single_folder(tmp_path: Path) -> None:
    for name, blob in (("a.zip", GOOD_ZIP), ("a.tgz", GOOD_TGZ)):
        (tmp_path / name).write_bytes(blob)
        root = unpack_archive(tmp_path / name, tmp_path / f"out-{name}")
        assert root.name == "d" and (root / "b.txt").read_bytes() == b"world"
    assert sniff_format(tmp_path / "a.zip") == "zip"
    assert sniff_format(tmp_path / "a.tgz") == "tar.gz"
    (tmp_path / "log.gz").write_bytes(gzip.compress(b"FLASER 2 1 1\n"))
    assert sniff_format(tmp_path / "log.gz") == "gzip"


CAMERA = """%YAML:1.0
image_width: 1280
image_height: 560
camera_matrix: !!opencv-matrix
  rows: 3
  cols: 3
  dt: d
  data: [ 800., 0., 640., 0., 800., 280., 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
  rows: 1
  cols: 5
  dt: d
  data: [ 0., 0., 0., 0., 0. ]
rectification_matrix: !!opencv-matrix
  rows: 3
  cols: 3
  dt: d
  data: [ 1., 0., 0., 0., 1., 0., 0., 0., 1. ]
projection_matrix: !!opencv-matrix
  rows: 3
  cols: 4
  dt: d
  data: [ 800., 0., 640., 0., 0., 800., 280., 0., 0., 0., 1., 0. ]
"""


@pytest.mark.parametrize(
    ("old", "new", "pattern"),
    [
        ("data: [ 800., 0., 640., 0., 800.", "data: [ 800., a, 640., 0., 800.", "camera_matrix"),
        ("data: [ 800., 0., 640., 0., 800.", "data: [ [800., 0.], 640., 0., 800.", "camera_matrix"),
        (
            "  rows: 3\n  cols: 3\n  dt: d\n  data: [ 800.",
            "  rows: 1000000\n  cols: 1000000\n  dt: d\n  data: [ 800.",
            "1000000 x 1000000",
        ),
        ("  dt: d\n  data: [ 800.", "  dt: q\n  data: [ 800.", "camera_matrix"),
        ("image_width: 1280", "image_width: [1, 2]", "image_width"),
        ("%YAML:1.0", "\x00{{{", "not valid OpenCV YAML"),
    ],
    ids=["letters", "nested", "huge", "dtype-q", "width-sequence", "garbage"],
)
def test_camera_yaml_fuzz_is_a_dataset_error(old: str, new: str, pattern: str) -> None:
    assert old in CAMERA
    with pytest.raises(DatasetError, match=pattern) as caught:
        parse_camera(CAMERA.replace(old, new, 1), "left_camera.yaml")
    assert caught.value.file == "left_camera.yaml"
    assert "OpenCV(" not in str(caught.value)  # no library paths in the message


def test_good_camera_yaml_parses() -> None:
    camera = parse_camera(CAMERA, "left_camera.yaml")
    assert (camera.width, camera.height) == (1280, 560)
