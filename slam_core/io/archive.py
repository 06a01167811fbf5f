"""Safe unpacking of an untrusted dataset archive (zip, tar, tar.gz) into a new folder.

The one unpacker of the project (the CLI and the service). An archive is untrusted:

- names: absolute paths, ``..``, control characters, components over 255 bytes, paths
  over 1024 bytes, and a file and a folder of the same name are refused before the file
  system sees them;
- members: links, devices and FIFOs, encrypted zip members and compression methods
  zipfile cannot inflate are refused before they are read;
- bytes: the bytes actually inflated (not the sizes headers claim) and the member count
  are capped, so a bomb stops early; memory stays at one block whatever the input;
- integrity: every member is read to its end (zip CRC-32) and a tar(.gz) to the end of
  the file (gzip CRC and length, no garbage after the archive).

Every read of the archive goes through :func:`_guard`, which turns whatever the
decompressors raise into an :class:`ArchiveError` naming the member. On any refusal the
destination is removed, so nothing half-made remains.
"""

from __future__ import annotations

import errno
import gzip
import io
import lzma
import shutil
import stat
import struct
import tarfile
import zipfile
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path, PurePosixPath
from typing import IO

from slam_core.errors import ArchiveError

BLOCK = 1 << 20
DEFAULT_MAX_BYTES = 50 << 30
DEFAULT_MAX_FILES = 200_000
MAX_NAME_BYTES = 255
MAX_PATH_BYTES = 1024
# tar pax and GNU long-name headers are read whole by tarfile: a header this big is hostile.
MAX_HEADER_BYTES = 16 << 20
ARCHIVE_KINDS = ("zip", "tar.gz", "tar")
_ZIP_METHODS = {
    zipfile.ZIP_STORED: "stored",
    zipfile.ZIP_DEFLATED: "deflate",
    zipfile.ZIP_BZIP2: "bzip2",
    zipfile.ZIP_LZMA: "lzma",
}
# What the decompressors and parsers raise on bad input; anything else is a bug.
_INPUT_ERRORS = (
    zipfile.BadZipFile,
    zipfile.LargeZipFile,
    tarfile.TarError,
    EOFError,
    zlib.error,
    lzma.LZMAError,
    struct.error,
    RuntimeError,
    NotImplementedError,
    ValueError,
    OverflowError,
)
# OS errors that are the host's problem (disk full, ...), not the archive's.
_HOST_ERRNOS = {
    errno.ENOSPC,
    errno.EDQUOT,
    errno.EIO,
    errno.EROFS,
    errno.EMFILE,
    errno.ENFILE,
    errno.ENOMEM,
    errno.EACCES,
    errno.EPERM,
}


def _shown(name: str) -> str:
    return repr(name if len(name) <= 80 else name[:77] + "...")


@contextmanager
def _guard(kind: str, name: str | None = None) -> Iterator[None]:
    """Turn any failure of reading the archive (or member ``name``) into an ArchiveError."""
    where = f"{kind} member {_shown(name)}" if name is not None else f"{kind} archive"
    try:
        yield
    except ArchiveError:
        raise
    except OSError as exc:
        if exc.errno in _HOST_ERRNOS:
            raise
        reason = exc.strerror or str(exc) or type(exc).__name__
        # errno None: a decoder's complaint (BadGzipFile, bz2), not the file system's.
        what = "corrupt or truncated" if exc.errno is None else "cannot be unpacked"
        raise ArchiveError(f"{where}: {what} ({reason})", file=name) from exc
    except _INPUT_ERRORS as exc:
        reason = str(exc) or type(exc).__name__
        raise ArchiveError(f"{where}: corrupt or truncated ({reason})", file=name) from exc


def _is_tar_header(block: bytes) -> bool:
    try:
        tarfile.TarInfo.frombuf(block, "utf-8", "surrogateescape")
    except (tarfile.HeaderError, ValueError):
        return False
    return True


def sniff_format(path: Path) -> str | None:
    """``"zip"``, ``"tar.gz"``, ``"tar"``, ``"gzip"`` (not a tar inside) or None."""
    with path.open("rb") as fh:
        head = fh.read(512)
    if head.startswith((b"PK\x03\x04", b"PK\x05\x06")):
        return "zip"
    if head.startswith(b"\x1f\x8b"):
        try:
            with gzip.open(path, "rb") as gz:
                inner = gz.read(512)
        except (OSError, EOFError, zlib.error):
            inner = b""
        return "tar.gz" if _is_tar_header(inner) else "gzip"
    return "tar" if _is_tar_header(head) else None


def is_archive(path: Path) -> bool:
    return path.is_file() and sniff_format(path) in ARCHIVE_KINDS


def _member_path(name: str) -> PurePosixPath:
    normalized = name.replace("\\", "/")
    pure = PurePosixPath(normalized)
    # A drive letter ("C:") is absolute on Windows, where such archives are made.
    if normalized.startswith("/") or (pure.parts and pure.parts[0].endswith(":")):
        raise ArchiveError(f"member {_shown(name)} has an absolute path", file=name)
    if ".." in pure.parts:
        raise ArchiveError(f"member {_shown(name)} climbs out of the archive with '..'", file=name)
    if any(ord(c) < 32 or ord(c) == 127 for c in name):
        raise ArchiveError(f"member {_shown(name)} has a control character in its name")
    parts = [p for p in pure.parts if p not in ("", ".")]
    encoded = [p.encode("utf-8", "surrogateescape") for p in parts]
    if any(len(p) > MAX_NAME_BYTES for p in encoded):
        raise ArchiveError(
            f"member {_shown(name)} has a name component over {MAX_NAME_BYTES} bytes"
        )
    if sum(len(p) + 1 for p in encoded) > MAX_PATH_BYTES:
        raise ArchiveError(f"member {_shown(name)} has a path over {MAX_PATH_BYTES} bytes")
    return PurePosixPath(*parts)


class _Tree:
    """What was unpacked so far: caps, and which names are files and which folders."""

    def __init__(self, kind: str, dest: Path, max_bytes: int, max_files: int) -> None:
        self.kind = kind
        self.dest = dest
        self.max_bytes = max_bytes
        self.max_files = max_files
        self.bytes = 0
        self.files = 0
        self.kinds: dict[PurePosixPath, str] = {}

    def add_bytes(self, n: int) -> None:
        self.bytes += n
        if self.bytes > self.max_bytes:
            raise ArchiveError(f"unpacks to more than {self.max_bytes} bytes (archive bomb?)")

    def target(self, name: str, *, is_dir: bool) -> Path | None:
        """Where member ``name`` goes (None: the archive root itself), after every check."""
        self.files += 1
        if self.files > self.max_files:
            raise ArchiveError(f"has more than {self.max_files} members (archive bomb?)")
        pure = _member_path(name)
        if not pure.parts:
            return None
        for parent in list(pure.parents)[:-1]:
            if self.kinds.setdefault(parent, "dir") != "dir":
                raise ArchiveError(
                    f"member {_shown(name)} is inside {str(parent)!r}, which is a file",
                    file=name,
                )
        kind = "dir" if is_dir else "file"
        seen = self.kinds.get(pure)
        if seen is not None and (seen == "file" or not is_dir):
            raise ArchiveError(f"member {_shown(name)} appears twice", file=name)
        self.kinds[pure] = kind
        return self.dest.joinpath(*pure.parts)

    def file_target(self, name: str, *, is_dir: bool) -> Path | None:
        """Where the file member ``name`` goes; None for a folder (made here) or the root."""
        target = self.target(name, is_dir=is_dir)
        if target is not None and is_dir:
            target.mkdir(parents=True, exist_ok=True)
            return None
        return target

    def write(self, name: str, src: IO[bytes], target: Path) -> None:
        target.parent.mkdir(parents=True, exist_ok=True)
        with target.open("xb") as out, _guard(self.kind, name):
            while chunk := src.read(BLOCK):
                self.add_bytes(len(chunk))
                out.write(chunk)


def _zip_end_record(archive: Path) -> int | None:
    """Entries the zip's end record declares (read before zipfile lists them all), after
    checking that nothing follows the record and its comment; None when there is none."""
    with archive.open("rb") as fh:
        # zipfile's own end-record reader (stable since Python 2).
        record = zipfile._EndRecData(fh)  # type: ignore[attr-defined]
        end = fh.seek(0, 2)
    if record is None:
        return None
    location = record[zipfile._ECD_LOCATION]  # type: ignore[attr-defined]
    declared_end = location + zipfile.sizeEndCentDir + record[zipfile._ECD_COMMENT_SIZE]  # type: ignore[attr-defined]
    if end > declared_end:
        raise ArchiveError(f"has {end - declared_end} bytes after the end of the zip archive")
    return int(record[zipfile._ECD_ENTRIES_TOTAL])  # type: ignore[attr-defined]


def _unpack_zip(archive: Path, tree: _Tree) -> None:
    declared = _zip_end_record(archive)
    if declared is not None and declared > tree.max_files:
        raise ArchiveError(f"has more than {tree.max_files} members (archive bomb?)")
    # The outer guard covers the central directory; the inner one names the member.
    with _guard(tree.kind), zipfile.ZipFile(archive) as zf:
        for info in zf.infolist():
            mode = info.external_attr >> 16
            kind = stat.S_IFMT(mode)  # 0 when the archiver recorded no Unix file type
            if stat.S_ISLNK(mode):
                raise ArchiveError(f"member {_shown(info.filename)} is a symbolic link")
            if kind and kind not in (stat.S_IFREG, stat.S_IFDIR):
                raise ArchiveError(f"member {_shown(info.filename)} is not a regular file")
            if info.flag_bits & 0x1:
                raise ArchiveError(f"member {_shown(info.filename)} is encrypted")
            if info.compress_type not in _ZIP_METHODS:
                raise ArchiveError(
                    f"member {_shown(info.filename)} uses compression method "
                    f"{info.compress_type}; supported: {', '.join(_ZIP_METHODS.values())}"
                )
            target = tree.file_target(info.filename, is_dir=info.is_dir())
            if target is None:
                continue
            with _guard(tree.kind, info.filename), zf.open(info) as src:
                tree.write(info.filename, src, target)


class _BoundedReads:
    """A file wrapper that refuses single reads over ``limit`` (tarfile reads headers whole)."""

    def __init__(self, raw: io.BufferedIOBase, limit: int) -> None:
        self.raw, self.limit = raw, limit

    def read(self, size: int = -1) -> bytes:
        if size < 0 or size > self.limit:
            raise ArchiveError(f"has a tar header over {self.limit} bytes")
        return self.raw.read(size)

    def seek(self, offset: int, whence: int = 0) -> int:
        return self.raw.seek(offset, whence)

    def tell(self) -> int:
        return self.raw.tell()


def _drain(raw: io.BufferedIOBase, tree: _Tree) -> None:
    """Read to the end: gzip checks its CRC and length there; only zero padding may follow."""
    while chunk := raw.read(BLOCK):
        tree.add_bytes(len(chunk))
        if chunk.count(0) != len(chunk):
            raise ArchiveError("has data after the end of the tar archive")


def _unpack_tar(archive: Path, tree: _Tree, compressed: bool) -> None:
    # The outer guard covers headers and the stream; the inner one names the member.
    with (
        _guard(tree.kind),
        gzip.open(archive, "rb") if compressed else archive.open("rb") as raw,
        tarfile.open(fileobj=_BoundedReads(raw, MAX_HEADER_BYTES), mode="r:") as tf,  # type: ignore[call-overload]
    ):
        for member in tf:
            if member.issym() or member.islnk():
                raise ArchiveError(f"member {_shown(member.name)} is a link")
            if not (member.isdir() or member.isfile()):
                raise ArchiveError(f"member {_shown(member.name)} is not a regular file")
            target = tree.file_target(member.name, is_dir=member.isdir())
            if target is None:
                continue
            with _guard(tree.kind, member.name):
                src = tf.extractfile(member)
            if src is None:
                raise ArchiveError(f"member {_shown(member.name)} cannot be read")
            with src:
                tree.write(member.name, src, target)
        _drain(raw, tree)


def unpack_archive(
    archive: Path,
    dest: Path,
    *,
    max_bytes: int = DEFAULT_MAX_BYTES,
    max_files: int = DEFAULT_MAX_FILES,
) -> Path:
    """Unpack ``archive`` into the new folder ``dest``; return the dataset root inside it.

    The root is ``dest`` itself or its single top-level folder (DATASET.md allows both).
    Raises :class:`ArchiveError` with a message naming the member and the problem.
    """
    kind = sniff_format(archive)
    if kind not in ARCHIVE_KINDS:
        raise ArchiveError("not a zip or tar.gz archive (unknown file signature)")
    dest.mkdir(parents=True, exist_ok=False)
    tree = _Tree(kind, dest.resolve(), max_bytes, max_files)
    try:
        if kind == "zip":
            _unpack_zip(archive, tree)
        else:
            _unpack_tar(archive, tree, compressed=kind == "tar.gz")
    except BaseException:
        shutil.rmtree(dest, ignore_errors=True)
        raise
    return dataset_root(dest)


def dataset_root(folder: Path) -> Path:
    """The dataset folder inside an unpacked archive: its root or its one top-level folder."""
    if (folder / "sensor_data").is_dir() or (folder / "param").is_dir():
        return folder
    entries = [p for p in folder.iterdir() if not p.name.startswith(("__MACOSX", "."))]
    if len(entries) == 1 and entries[0].is_dir():
        return entries[0]
    return folder
