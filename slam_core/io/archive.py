"""Safe unpacking of a dataset archive (zip, tar, tar.gz) into a folder.

Refuses absolute paths, ``..`` components, links and device files, and caps the unpacked
size and member count so an archive bomb cannot fill the disk.
"""

from __future__ import annotations

import shutil
import tarfile
import zipfile
from pathlib import Path, PurePosixPath

from slam_core.errors import DatasetError

DEFAULT_MAX_BYTES = 50 << 30
DEFAULT_MAX_FILES = 200_000


def is_archive(path: Path) -> bool:
    return path.is_file() and (zipfile.is_zipfile(path) or tarfile.is_tarfile(path))


def _safe_name(name: str, archive: Path) -> PurePosixPath:
    normalized = name.replace("\\", "/")
    pure = PurePosixPath(normalized)
    # A drive letter ("C:") is absolute on Windows, where such archives are made.
    if normalized.startswith("/") or (pure.parts and ":" in pure.parts[0]):
        raise DatasetError(f"member '{name}' has an absolute path", file=archive)
    if ".." in pure.parts:
        raise DatasetError(f"member '{name}' escapes the archive with '..'", file=archive)
    return pure


def extract_archive(
    archive: Path,
    dest: Path,
    *,
    max_bytes: int = DEFAULT_MAX_BYTES,
    max_files: int = DEFAULT_MAX_FILES,
) -> Path:
    """Unpack ``archive`` into the new folder ``dest`` and return ``dest``.

    On any refusal ``dest`` is removed again, so nothing half-made stays behind.
    """
    dest.mkdir(parents=True, exist_ok=False)
    try:
        if zipfile.is_zipfile(archive):
            _extract_zip(archive, dest, max_bytes, max_files)
        elif tarfile.is_tarfile(archive):
            _extract_tar(archive, dest, max_bytes, max_files)
        else:
            raise DatasetError("not a zip or tar archive", file=archive)
    except BaseException:
        shutil.rmtree(dest, ignore_errors=True)
        raise
    return dest


def _budget(total: int, count: int, max_bytes: int, max_files: int, archive: Path) -> None:
    if count > max_files:
        raise DatasetError(f"more than {max_files} members", file=archive)
    if total > max_bytes:
        raise DatasetError(f"unpacks to more than {max_bytes} bytes", file=archive)


def _copy_capped(src, dst_path: Path, remaining: int, archive: Path, name: str) -> int:  # type: ignore[no-untyped-def]
    written = 0
    with dst_path.open("wb") as out:
        while chunk := src.read(1 << 20):
            written += len(chunk)
            if written > remaining:
                raise DatasetError(f"member '{name}' unpacks past the size cap", file=archive)
            out.write(chunk)
    return written


def _extract_zip(archive: Path, dest: Path, max_bytes: int, max_files: int) -> None:
    try:
        with zipfile.ZipFile(archive) as zf:
            infos = zf.infolist()
            _budget(sum(i.file_size for i in infos), len(infos), max_bytes, max_files, archive)
            total = 0
            for info in infos:
                pure = _safe_name(info.filename, archive)
                mode = info.external_attr >> 16
                if (mode & 0o170000) == 0o120000:
                    raise DatasetError(f"member '{info.filename}' is a link", file=archive)
                target = dest.joinpath(*pure.parts)
                if info.is_dir():
                    target.mkdir(parents=True, exist_ok=True)
                    continue
                target.parent.mkdir(parents=True, exist_ok=True)
                # Declared sizes can lie; count the bytes actually inflated.
                with zf.open(info) as src:
                    total += _copy_capped(src, target, max_bytes - total, archive, info.filename)
    except (zipfile.BadZipFile, EOFError, OSError) as exc:
        if isinstance(exc, OSError) and not isinstance(exc, EOFError) and exc.errno is not None:
            raise
        raise DatasetError(f"corrupt or truncated zip ({exc})", file=archive) from exc


def _extract_tar(archive: Path, dest: Path, max_bytes: int, max_files: int) -> None:
    try:
        with tarfile.open(archive, "r:*") as tf:
            total = 0
            count = 0
            for member in tf:
                count += 1
                _budget(total + max(member.size, 0), count, max_bytes, max_files, archive)
                pure = _safe_name(member.name, archive)
                if member.issym() or member.islnk():
                    raise DatasetError(f"member '{member.name}' is a link", file=archive)
                if not (member.isdir() or member.isfile()):
                    raise DatasetError(
                        f"member '{member.name}' is not a regular file", file=archive
                    )
                target = dest.joinpath(*pure.parts) if pure.parts else dest
                if member.isdir():
                    target.mkdir(parents=True, exist_ok=True)
                    continue
                target.parent.mkdir(parents=True, exist_ok=True)
                src = tf.extractfile(member)
                if src is None:
                    raise DatasetError(f"member '{member.name}' cannot be read", file=archive)
                total += _copy_capped(src, target, max_bytes - total, archive, member.name)
    except (tarfile.TarError, EOFError, zlib_error()) as exc:
        raise DatasetError(f"corrupt or truncated tar archive ({exc})", file=archive) from exc


def zlib_error() -> type[Exception]:
    import zlib

    return zlib.error


def dataset_root(folder: Path) -> Path:
    """The dataset folder inside an unpacked archive: its root or its one top-level folder."""
    if (folder / "sensor_data").is_dir() or (folder / "param").is_dir():
        return folder
    entries = [p for p in folder.iterdir() if not p.name.startswith(("__MACOSX", "."))]
    if len(entries) == 1 and entries[0].is_dir():
        return entries[0]
    return folder
