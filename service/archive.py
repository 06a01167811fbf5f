"""Safe unpacking of an uploaded dataset archive (zip, tar, tar.gz).

An upload is untrusted: members with absolute paths or ``..`` components, links of any
kind, device files and FIFOs are refused, every target is checked to stay inside the
destination, and the bytes actually inflated (not the sizes the headers claim) and the
member count are capped so an archive bomb stops early. On any refusal the destination is
removed, so nothing half-made remains.
"""

from __future__ import annotations

import gzip
import shutil
import stat
import tarfile
import zipfile
import zlib
from pathlib import Path, PurePosixPath
from typing import IO

_BLOCK = 1 << 20


class ArchiveError(Exception):
    """The upload is not an archive we unpack, or it is unsafe or corrupt."""


def sniff_format(path: Path) -> str:
    """``"zip"``, ``"tar.gz"`` or ``"tar"`` from the file's first bytes."""
    with path.open("rb") as fh:
        head = fh.read(512)
    if head.startswith((b"PK\x03\x04", b"PK\x05\x06")):
        return "zip"
    if head.startswith(b"\x1f\x8b"):
        return "tar.gz"
    if len(head) >= 262 and head[257:262] == b"ustar":
        return "tar"
    raise ArchiveError("not a zip or tar.gz archive (unknown file signature)")


def _member_path(name: str) -> PurePosixPath:
    normalized = name.replace("\\", "/")
    pure = PurePosixPath(normalized)
    if normalized.startswith("/") or (pure.parts and pure.parts[0].endswith(":")):
        raise ArchiveError(f"archive member {name!r} has an absolute path")
    if ".." in pure.parts:
        raise ArchiveError(f"archive member {name!r} climbs out of the archive with '..'")
    return PurePosixPath(*[p for p in pure.parts if p not in ("", ".")])


class _Budget:
    def __init__(self, max_bytes: int, max_files: int) -> None:
        self.max_bytes = max_bytes
        self.max_files = max_files
        self.bytes = 0
        self.files = 0

    def count_member(self) -> None:
        self.files += 1
        if self.files > self.max_files:
            raise ArchiveError(f"archive has more than {self.max_files} members (archive bomb?)")

    def add_bytes(self, n: int) -> None:
        self.bytes += n
        if self.bytes > self.max_bytes:
            raise ArchiveError(
                f"archive unpacks to more than {self.max_bytes} bytes (archive bomb?)"
            )


def _target(dest: Path, pure: PurePosixPath) -> Path:
    target = dest.joinpath(*pure.parts)
    resolved = target.resolve()
    if resolved != dest and dest not in resolved.parents:
        raise ArchiveError(f"archive member {str(pure)!r} would be written outside the dataset")
    return target


def _copy(src: IO[bytes], target: Path, budget: _Budget) -> None:
    if target.exists():
        raise ArchiveError(f"archive member {target.name!r} appears twice")
    target.parent.mkdir(parents=True, exist_ok=True)
    with target.open("xb") as out:
        while chunk := src.read(_BLOCK):
            budget.add_bytes(len(chunk))
            out.write(chunk)


def _unpack_zip(archive: Path, dest: Path, budget: _Budget) -> None:
    with zipfile.ZipFile(archive) as zf:
        for info in zf.infolist():
            budget.count_member()
            pure = _member_path(info.filename)
            mode = info.external_attr >> 16
            if stat.S_ISLNK(mode):
                raise ArchiveError(f"archive member {info.filename!r} is a symbolic link")
            kind = stat.S_IFMT(mode)  # 0 when the archiver recorded no Unix file type
            if kind and kind not in (stat.S_IFREG, stat.S_IFDIR):
                raise ArchiveError(f"archive member {info.filename!r} is not a regular file")
            if not pure.parts:
                continue
            target = _target(dest, pure)
            if info.is_dir():
                target.mkdir(parents=True, exist_ok=True)
                continue
            with zf.open(info) as src:
                _copy(src, target, budget)


def _unpack_tar(archive: Path, dest: Path, budget: _Budget, mode: str) -> None:
    with tarfile.open(archive, mode) as tf:  # type: ignore[call-overload]
        for member in tf:
            budget.count_member()
            pure = _member_path(member.name)
            if member.issym() or member.islnk():
                raise ArchiveError(f"archive member {member.name!r} is a link")
            if not (member.isdir() or member.isfile()):
                raise ArchiveError(f"archive member {member.name!r} is not a regular file")
            if not pure.parts:
                continue
            target = _target(dest, pure)
            if member.isdir():
                target.mkdir(parents=True, exist_ok=True)
                continue
            src = tf.extractfile(member)
            if src is None:
                raise ArchiveError(f"archive member {member.name!r} cannot be read")
            with src:
                _copy(src, target, budget)


def unpack_archive(archive: Path, dest: Path, *, max_bytes: int, max_files: int) -> Path:
    """Unpack ``archive`` into the new folder ``dest``; return the dataset root inside it.

    The root is ``dest`` itself or its single top-level folder (DATASET.md allows both).
    Raises :class:`ArchiveError` with a message naming the problem.
    """
    kind = sniff_format(archive)
    dest.mkdir(parents=True, exist_ok=False)
    dest = dest.resolve()
    budget = _Budget(max_bytes, max_files)
    try:
        if kind == "zip":
            _unpack_zip(archive, dest, budget)
        else:
            _unpack_tar(archive, dest, budget, "r:gz" if kind == "tar.gz" else "r:")
    except ArchiveError:
        shutil.rmtree(dest, ignore_errors=True)
        raise
    except (
        zipfile.BadZipFile,
        tarfile.TarError,
        gzip.BadGzipFile,
        EOFError,
        zlib.error,
        ValueError,
    ) as exc:
        shutil.rmtree(dest, ignore_errors=True)
        raise ArchiveError(f"corrupt or truncated {kind} archive: {exc}") from exc
    except BaseException:
        shutil.rmtree(dest, ignore_errors=True)
        raise
    return find_dataset_root(dest)


def find_dataset_root(folder: Path) -> Path:
    if (folder / "sensor_data").is_dir() or (folder / "param").is_dir():
        return folder
    entries = [p for p in folder.iterdir() if not p.name.startswith(("__MACOSX", "."))]
    if len(entries) == 1 and entries[0].is_dir():
        return entries[0]
    return folder
