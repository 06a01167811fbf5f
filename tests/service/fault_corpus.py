"""A corpus of malformed requests for the fault-injection suite, built from a tiny dataset.

Each case is one HTTP request and the statuses it may get. Cases are grouped by the
class of failure they probe (archives, dataset files, JSON bodies, uploads, headers,
names, other keys' ids); the builders are deterministic (seeded).
"""

from __future__ import annotations

import gzip
import io
import json
import random
import shutil
import struct
import tarfile
import zipfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from slam_core.config import RunParams

REFUSED = frozenset({400, 404, 409, 413, 415, 422, 429, 431})
ANY_4XX = frozenset(range(400, 500))
OK_OR_REFUSED = ANY_4XX | {200, 201, 204, 206}


@dataclass
class Case:
    """One request: ``method path`` with ``content`` or ``json_text``, and what may come back."""

    group: str
    name: str
    method: str
    path: str
    content: bytes | None = None
    headers: dict[str, str] = field(default_factory=dict)
    params: dict[str, str] | None = None
    allowed: frozenset[int] = ANY_4XX
    who: str = "alice"
    raw: bool = False


# --- the tiny dataset and its archives -----------------------------------------------------
def tiny_dataset(drive: Path, out: Path, scans: int = 60) -> Path:
    """The first ``scans`` lidar scans of ``drive`` with the sensor rows of that span."""
    shutil.copytree(drive / "param", out / "param")
    (out / "sensor_data").mkdir(parents=True)
    lidar = (drive / "sensor_data" / "lidar.csv").read_text().splitlines()[:scans]
    last = int(lidar[-1].split(",", 1)[0])
    (out / "sensor_data" / "lidar.csv").write_text("\n".join(lidar) + "\n")
    for name in ("encoder.csv", "fog.csv"):
        rows = (drive / "sensor_data" / name).read_text().splitlines()
        kept = [r for r in rows if int(r.split(",", 1)[0]) <= last + 50_000_000]
        (out / "sensor_data" / name).write_text("\n".join(kept) + "\n")
    return out


def zip_of(folder: Path, top: str = "d", method: int = zipfile.ZIP_DEFLATED) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", method) as zf:
        for path in sorted(folder.rglob("*")):
            if path.is_file():
                zf.write(path, f"{top}/{path.relative_to(folder)}")
    return buf.getvalue()


def tar_gz_of(folder: Path) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        tf.add(folder, arcname="d")
    return buf.getvalue()


def zip_entries(entries: list[tuple[zipfile.ZipInfo | str, bytes]]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for info, data in entries:
            zf.writestr(info, data)
    return buf.getvalue()


def tar_members(
    members: list[tuple[tarfile.TarInfo, bytes]], fmt: int = tarfile.PAX_FORMAT
) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz", format=fmt) as tf:
        for info, data in members:
            info.size = len(data) if info.isfile() else 0
            tf.addfile(info, io.BytesIO(data) if info.isfile() else None)
    return buf.getvalue()


def _tar_info(name: str, kind: bytes = tarfile.REGTYPE, link: str = "") -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.type = kind
    info.linkname = link
    return info


def zip_with_method(data: bytes, method: int) -> bytes:
    """A one-member deflate zip with the method field patched (local and central headers)."""
    raw = bytearray(data)
    for sig, offset in ((b"PK\x03\x04", 8), (b"PK\x01\x02", 10)):
        at = raw.find(sig)
        while at != -1:
            struct.pack_into("<H", raw, at + offset, method)
            at = raw.find(sig, at + 4)
    return bytes(raw)


def zip_with_flag(data: bytes, flag: int) -> bytes:
    raw = bytearray(data)
    for sig, offset in ((b"PK\x03\x04", 6), (b"PK\x01\x02", 8)):
        at = raw.find(sig)
        while at != -1:
            (old,) = struct.unpack_from("<H", raw, at + offset)
            struct.pack_into("<H", raw, at + offset, old | flag)
            at = raw.find(sig, at + 4)
    return bytes(raw)


def archive_cases(tiny: Path) -> Iterator[tuple[str, bytes]]:
    """Malformed archives: (name, bytes)."""
    rng = random.Random(13)
    good_zip, good_tgz = zip_of(tiny), tar_gz_of(tiny)
    for label, blob in (("zip", good_zip), ("tgz", good_tgz)):
        for k in range(1, 9):
            yield f"{label}-truncated-{k}", blob[:-k]
        for i in range(1, 31):
            yield f"{label}-cut-{i}", blob[: len(blob) * i // 31]
        for k in (1, 8, 512):
            yield f"{label}-garbage-{k}", blob + bytes(rng.randrange(1, 256) for _ in range(k))
        for i in range(40):
            flipped = bytearray(blob)
            flipped[rng.randrange(len(blob))] ^= 1 << rng.randrange(8)
            yield f"{label}-bitflip-{i}", bytes(flipped)
    yield "tgz-second-member-garbage", good_tgz + gzip.compress(b"not a tar at all" * 10)
    one = zip_entries([("d/a.txt", b"hello" * 100)])
    for method in (1, 6, 9, 10, 14, 18, 19, 93, 95, 96, 97, 98, 99):
        yield f"zip-method-{method}", zip_with_method(one, method)
    yield "zip-encrypted", zip_with_flag(one, 0x1)
    yield "zip-strong-encryption", zip_with_flag(one, 0x41)
    long_part = "a" * 300
    names = {
        "long-component": f"d/{long_part}.txt",
        "long-path": "d/" + "/".join(["b" * 99] * 43),
        "newline": "d/a\nb.txt",
        "nul": "d/a\x00b",
        "backslash-dotdot": "..\\..\\evil.txt",
        "drive-letter": "C:/evil.txt",
        "dotdot-inner": "d/x/../../../evil.txt",
        "absolute": "/tmp/evil.txt",
        "only-dots": "./././",
        "unicode": "d/\u00e9\u6f22\u5b57.txt",
        "rtl-override": "d/\u202etxt.exe",
    }
    for label, name in names.items():
        yield f"zip-name-{label}", zip_entries([(name, b"x")])
    yield "zip-file-then-dir", zip_entries([("d/x", b"1"), ("d/x/y", b"2")])
    yield "zip-dir-then-file", zip_entries([("d/x/", b""), ("d/x", b"2")])
    yield "zip-duplicate", zip_entries([("d/x", b"1"), ("d/x", b"2")])
    yield "zip-empty", zip_entries([])
    yield "zip-only-dirs", zip_entries([("d/", b""), ("d/e/", b"")])
    link = zipfile.ZipInfo("d/sensor_data")
    link.create_system = 3
    link.external_attr = 0o120777 << 16
    yield "zip-symlink", zip_entries([(link, b"/etc")])
    fifo = zipfile.ZipInfo("d/fifo")
    fifo.create_system = 3
    fifo.external_attr = 0o010644 << 16
    yield "zip-fifo", zip_entries([(fifo, b"")])
    yield "zip-many", zip_entries([(f"d/f{i}", b"") for i in range(2100)])
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf, zf.open("d/zeros", "w") as fh:
        for _ in range(120):
            fh.write(b"\0" * (1 << 20))
    yield "zip-bomb", buf.getvalue()
    yield "zip-in-zip", zip_entries([("d/inner.zip", good_zip)])
    for label, kind in (
        ("symlink", tarfile.SYMTYPE),
        ("hardlink", tarfile.LNKTYPE),
        ("chr", tarfile.CHRTYPE),
        ("blk", tarfile.BLKTYPE),
        ("fifo", tarfile.FIFOTYPE),
    ):
        yield f"tar-{label}", tar_members([(_tar_info("d/x", kind, "/etc/passwd"), b"")])
    yield "tar-dotdot", tar_members([(_tar_info("../evil.txt"), b"x")])
    yield "tar-absolute", tar_members([(_tar_info("/tmp/evil.txt"), b"x")])
    yield "tar-long-name", tar_members([(_tar_info("d/" + long_part), b"x")])
    yield (
        "tar-gnu-long-name",
        tar_members([(_tar_info("d/" + "c" * 5000), b"x")], tarfile.GNU_FORMAT),
    )
    yield (
        "tar-file-then-dir",
        tar_members([(_tar_info("d/x"), b"1"), (_tar_info("d/x", tarfile.DIRTYPE), b"")]),
    )
    yield (
        "tar-dir-then-file",
        tar_members([(_tar_info("d/x", tarfile.DIRTYPE), b""), (_tar_info("d/x"), b"1")]),
    )
    yield "tar-duplicate", tar_members([(_tar_info("d/x"), b"1"), (_tar_info("d/x"), b"2")])
    yield "tar-non-utf8-name", _tar_raw_name(b"d/\xff\xfe.txt")
    yield "tar-huge-pax", _tar_huge_header(tarfile.XHDTYPE)
    yield "tar-huge-gnu-longname", _tar_huge_header(tarfile.GNUTYPE_LONGNAME)
    yield "tar-size-lie", _tar_size_lie()
    for i in range(20):
        size = rng.choice((1, 3, 511, 512, 1024, 5000))
        yield f"random-{i}", bytes(rng.randrange(256) for _ in range(size))
    yield "gzip-of-text", gzip.compress(b"hello world\n" * 100)
    yield "gzip-header-only", b"\x1f\x8b\x08\x00\x00\x00\x00\x00\x00\x03"
    yield "zip-signature-only", b"PK\x03\x04"
    yield "zip-eocd-only", b"PK\x05\x06" + b"\0" * 18
    yield "tar-zero-blocks", b"\0" * 10240
    yield "png-header", b"\x89PNG\r\n\x1a\n" + b"\0" * 100
    yield "carmen-no-newline", b"FLASER 3 1 2 3" + b" 9" * 40_000
    yield "carmen-truncated-gz", gzip.compress(b"FLASER 2 1 1 0 0 0 0 0 0 1.0 h 1.0\n" * 500)[:-6]


def _tar_raw_name(name: bytes) -> bytes:
    info = tarfile.TarInfo("placeholder")
    info.size = 1
    block = bytearray(info.tobuf(tarfile.USTAR_FORMAT))
    block[0:100] = name.ljust(100, b"\0")
    block[148:156] = b" " * 8
    block[148:156] = b"%06o\0 " % sum(block)
    return gzip.compress(bytes(block) + b"x".ljust(512, b"\0") + b"\0" * 1024)


def _tar_huge_header(kind: bytes) -> bytes:
    """A tar whose pax / long-name header claims 64 MiB, followed by those zero bytes."""
    info = tarfile.TarInfo("././@LongLink" if kind == tarfile.GNUTYPE_LONGNAME else "pax")
    info.type = kind
    info.size = 64 << 20
    head = info.tobuf(tarfile.GNU_FORMAT)
    return gzip.compress(head + b"\0" * (64 << 20) + b"\0" * 1024, compresslevel=1)


def _tar_size_lie() -> bytes:
    info = tarfile.TarInfo("d/x")
    info.size = 10 << 20
    return gzip.compress(info.tobuf(tarfile.USTAR_FORMAT) + b"short")


# --- dataset files (a valid archive holding a broken file) ---------------------------------
def _edit_line(path: Path, line: int, cell: int, value: str) -> None:
    lines = path.read_text().splitlines()
    cells = lines[line].split(",")
    cells[cell] = value
    lines[line] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")


def _prepend(path: Path, head: bytes) -> None:
    path.write_bytes(head + path.read_bytes())


def _sensor_data_file(folder: Path) -> None:
    shutil.rmtree(folder / "sensor_data")
    (folder / "sensor_data").write_text("x")


CAMERA_FUZZ = {
    "sequence": "%YAML:1.0\ncamera_matrix: [1,2,3]\n",
    "letters": "  data: [1, a, 3, 4, 5, 6, 7, 8, 9]\n",
    "nested": "  data: [[1, 2], 3, 4, 5, 6, 7, 8, 9]\n",
    "huge": "  rows: 1000000\n  cols: 1000000\n",
    "dtype-q": "  dt: q\n",
    "garbage": "\x00\x01{{{[[[",
    "no-yaml": "just text\n",
    "width-nan": "%YAML:1.0\nimage_width: .nan\nimage_height: 10\n",
}


def dataset_edits() -> Iterator[tuple[str, Callable[[Path], None]]]:
    """(name, edit of a copy of the tiny dataset)."""
    lidar, encoder, fog = (Path("sensor_data") / n for n in ("lidar.csv", "encoder.csv", "fog.csv"))
    for rel in (lidar, encoder, fog):
        tag = rel.stem
        for label, value in (
            ("letters", "12.x"),
            ("nan", "nan"),
            ("inf", "inf"),
            ("empty", ""),
            ("huge", "1e400"),
        ):
            yield f"{tag}-cell-{label}", lambda d, r=rel, v=value: _edit_line(d / r, 2, 1, v)
        yield f"{tag}-stamp-overflow", lambda d, r=rel: _edit_line(d / r, 3, 0, "9" * 25)
        yield f"{tag}-stamp-negative", lambda d, r=rel: _edit_line(d / r, 0, 0, "-5")
        yield f"{tag}-stamp-back", lambda d, r=rel: _edit_line(d / r, 3, 0, "1")
        yield (
            f"{tag}-extra-column",
            lambda d, r=rel: (d / r).write_text((d / r).read_text().replace("\n", ",1\n", 3)),
        )
        yield (
            f"{tag}-not-utf8",
            lambda d, r=rel: (d / r).write_bytes(b"\xff\xfe" + (d / r).read_bytes()),
        )
        yield f"{tag}-empty-file", lambda d, r=rel: (d / r).write_bytes(b"")
        yield f"{tag}-missing", lambda d, r=rel: (d / r).unlink()
        yield f"{tag}-long-line", lambda d, r=rel: (d / r).write_bytes(b"1," * (2 << 20) + b"\n")
    for name in ("EncoderParameter.txt", "lidar_param.txt", "Vehicle2Lidar.txt", "Vehicle2FOG.txt"):
        path = Path("param") / name
        yield f"param-{name}-missing", lambda d, p=path: (d / p).unlink()
        yield f"param-{name}-garbage", lambda d, p=path: (d / p).write_bytes(b"\x00\xff garbage")
        yield (
            f"param-{name}-nan",
            lambda d, p=path: (d / p).write_text(
                "\n".join(
                    (line.split(":")[0] + ": nan" if ":" in line else line)
                    for line in (d / p).read_text().splitlines()
                )
            ),
        )
    for label, text in CAMERA_FUZZ.items():

        def fuzz(d: Path, t: str = text) -> None:
            cam = d / "param" / "left_camera.yaml"
            original = cam.read_text()
            if t.startswith(("%YAML", "\x00", "just")):
                cam.write_text(t)
            else:  # replace the first matching key of camera_matrix
                key = t.strip().split(":")[0]
                lines = original.splitlines()
                idx = next(i for i, line in enumerate(lines) if line.strip().startswith(key + ":"))
                lines[idx : idx + (1 if key != "rows" else 2)] = t.rstrip("\n").split("\n")
                cam.write_text("\n".join(lines) + "\n")

        yield f"camera-{label}", fuzz
    yield (
        "sensor-data-is-a-file",
        lambda d: (shutil.rmtree(d / "sensor_data"), (d / "sensor_data").write_text("x")),
    )
    yield "no-sensor-data", lambda d: shutil.rmtree(d / "sensor_data")


# --- JSON bodies of POST /v1/jobs ----------------------------------------------------------
def job_bodies(dataset_id: str) -> Iterator[tuple[str, bytes]]:
    """Malformed or loosely typed job bodies: (name, raw JSON bytes)."""

    def body(params: str) -> bytes:
        return f'{{"dataset_id": "{dataset_id}", "params": {params}}}'.encode()

    for lit in ("NaN", "Infinity", "-Infinity", "1e400", "-1e400", "1" + "0" * 5000):
        yield f"particles-{lit[:12]}", body(f'{{"particles": {lit}}}')
        yield f"resolution-{lit[:12]}", body(f'{{"resolution": {lit}}}')
    for surrogate in ("\\ud800", "\\udfff", "\\udc00abc", "a\\ud83d"):
        yield f"surrogate-value-{surrogate}", body(f'{{"correlation": "{surrogate}"}}')
        yield f"surrogate-key-{surrogate}", body(f'{{"{surrogate}": 1}}')
        yield f"surrogate-id-{surrogate}", f'{{"dataset_id": "{surrogate}"}}'.encode()
    yield "invalid-utf8", b'{"dataset_id": "\xff\xfe"}'
    yield "deep-nesting", b'{"params": ' + b"[" * 100_000 + b"]" * 100_000 + b"}"
    yield "not-json", b"{not json"
    yield "trailing-comma", body('{"particles": 5,}')
    for raw in (b"[]", b"null", b"1", b'"x"', b"true", b"{}"):
        yield f"top-level-{raw.decode()}", raw
    loose: dict[str, list[Any]] = {}
    for name, info in RunParams.model_fields.items():
        annotation = str(info.annotation)
        if "int" in annotation:
            loose[name] = ["30", True, 1.5, [], {}]
        elif "float" in annotation:
            loose[name] = ["0.5", True, [], {}]
        elif "bool" in annotation:
            loose[name] = [1, "true", None]
        elif "Literal" in annotation:
            loose[name] = [1, "no-such-choice", True]
        else:
            loose[name] = ["x", 5]
    for name, values in loose.items():
        for value in values:
            yield f"loose-{name}-{json.dumps(value)}", body(json.dumps({name: value}))
    for value in ("0", "-1", "10000000000", '"5"', "true", "1.5"):
        yield (
            f"chunk-scans-{value}",
            f'{{"dataset_id": "{dataset_id}", "chunk_scans": {value}}}'.encode(),
        )
    for bad_id in ("", "../x", "x" * 65, "ds_ä", "ds 1"):
        yield f"dataset-id-{bad_id[:10]!r}", json.dumps({"dataset_id": bad_id}).encode()
