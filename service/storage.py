"""A small storage interface over one root folder shared by the API and the workers.

Layout under the root::

    uploads/<upload_id>.part          archive bytes while they arrive
    datasets/<dataset_id>/data/       the unpacked, validated dataset
    jobs/<job_id>/checkpoints/        engine state (.npz) after each chunk, the final result,
                                      the texture plan and parts: written, then renamed
    jobs/<job_id>/artifacts/          finished outputs
    jobs/<job_id>/preview.png         the map so far, rewritten after each chunk
    tmp/                              half-made things; renamed into place or removed

Every path handed out is checked to lie under the root, so an id from a request can never
name a file outside it.
"""

from __future__ import annotations

import errno
import hashlib
import os
import re
import shutil
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


# Errnos of a file system out of room: the operator's problem, not the request's or the job's.
STORAGE_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})


def is_storage_full(exc: BaseException) -> bool:
    """The error is the storage running out of room (disk full, quota reached)."""
    return isinstance(exc, OSError) and exc.errno in STORAGE_FULL_ERRNOS


class StorageError(Exception):
    """A path would leave the storage root, or an id is not of the allowed form."""


def is_safe_name(name: str) -> bool:
    """A plain file name: no separators, no leading dot, no ``..``."""
    return bool(_NAME.match(name)) and ".." not in name


def sha256_file(path: Path, block: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        while chunk := fh.read(block):
            digest.update(chunk)
    return digest.hexdigest()


class Storage:
    """Files of datasets, uploads and jobs under ``root``."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root).resolve()

    # --- paths ---------------------------------------------------------------------------
    def _inside(self, path: Path) -> Path:
        resolved = path.resolve()
        if resolved != self.root and self.root not in resolved.parents:
            raise StorageError(f"path {path} leaves the storage root")
        return resolved

    @staticmethod
    def _check_id(value: str) -> str:
        if not _ID.match(value):
            raise StorageError(f"invalid id {value!r}")
        return value

    def ensure_layout(self) -> None:
        for sub in ("uploads", "datasets", "jobs", "tmp"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)

    def upload_path(self, upload_id: str) -> Path:
        return self._inside(self.root / "uploads" / f"{self._check_id(upload_id)}.part")

    def dataset_dir(self, dataset_id: str) -> Path:
        return self._inside(self.root / "datasets" / self._check_id(dataset_id))

    def dataset_data(self, dataset_id: str) -> Path:
        """The unpacked dataset folder handed to the core's reader."""
        return self.dataset_dir(dataset_id) / "data"

    def job_dir(self, job_id: str) -> Path:
        return self._inside(self.root / "jobs" / self._check_id(job_id))

    def checkpoint_dir(self, job_id: str) -> Path:
        return self.job_dir(job_id) / "checkpoints"

    def checkpoint_path(self, job_id: str, scans_done: int) -> Path:
        return self.checkpoint_dir(job_id) / f"state-{scans_done:09d}.npz"

    def latest_checkpoint(self, job_id: str) -> Path | None:
        folder = self.checkpoint_dir(job_id)
        if not folder.is_dir():
            return None
        found = sorted(p for p in folder.glob("state-*.npz") if p.is_file())
        return found[-1] if found else None

    def frames_dir(self, job_id: str) -> Path:
        """Frames written while the job's SLAM stage runs (zipped into the artefacts)."""
        return self.job_dir(job_id) / "frames"

    def artifacts_dir(self, job_id: str) -> Path:
        return self.job_dir(job_id) / "artifacts"

    def artifact_path(self, job_id: str, name: str) -> Path:
        if not is_safe_name(name):
            raise StorageError(f"invalid artifact name {name!r}")
        return self._inside(self.artifacts_dir(job_id) / name)

    def preview_path(self, job_id: str) -> Path:
        return self.job_dir(job_id) / "preview.png"

    # --- operations ----------------------------------------------------------------------
    def temp_path(self, prefix: str) -> Path:
        """A fresh name under ``tmp/`` (nothing created)."""
        (self.root / "tmp").mkdir(parents=True, exist_ok=True)
        return self.root / "tmp" / f"{prefix}-{uuid.uuid4().hex}"

    @contextmanager
    def atomic_file(self, target: Path) -> Iterator[Path]:
        """Yield a temporary path beside ``target``; rename it over ``target`` on success.

        A reader sees the old file or the new one, never half of one, even if the writer
        is killed: the rename is atomic on one file system.
        """
        target = self._inside(target)
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(f".{target.name}.{uuid.uuid4().hex}.tmp")
        try:
            yield tmp
            with tmp.open("rb") as fh:
                os.fsync(fh.fileno())
            os.replace(tmp, target)
        finally:
            tmp.unlink(missing_ok=True)

    def write_bytes_atomic(self, target: Path, data: bytes) -> None:
        with self.atomic_file(target) as tmp:
            tmp.write_bytes(data)

    def remove(self, path: Path) -> None:
        path = self._inside(path)
        if path.is_dir():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)

    def remove_checkpoints(self, job_id: str) -> None:
        """Drop what only a running job needs: checkpoints and the loose frames."""
        self.remove(self.checkpoint_dir(job_id))
        self.remove(self.frames_dir(job_id))

    def sweep(self, folder: str, max_age_s: float) -> int:
        """Remove entries of ``tmp/`` or ``uploads/`` untouched for ``max_age_s``.

        Half-made things of a process that died (an unpack, an abandoned upload whose
        record has expired) would otherwise stay forever.
        """
        base = self._inside(self.root / folder)
        if not base.is_dir():
            return 0
        cutoff = time.time() - max_age_s
        removed = 0
        for entry in base.iterdir():
            try:
                if entry.lstat().st_mtime < cutoff:
                    self.remove(entry)
                    removed += 1
            except OSError:
                continue
        return removed

    def is_reachable(self) -> bool:
        """The root exists and takes a write (what /readyz asks)."""
        try:
            self.ensure_layout()
            probe = self.root / "tmp" / f".probe-{uuid.uuid4().hex}"
            probe.write_bytes(b"ok")
            probe.unlink()
            return True
        except OSError:
            return False
