"""From a received archive to a registered dataset: unpack safely, validate, register.

Runs in a worker thread of the API process (it reads the whole dataset once). Every step
works under ``tmp/`` of the storage root; only a dataset that passed the core's reader is
renamed into ``datasets/`` and then registered, so a refused upload leaves nothing behind.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

from service.archive import ArchiveError, sniff_format, unpack_archive
from service.datasets_store import DatasetStore
from service.jobs_store import now_iso
from service.settings import Settings
from service.storage import Storage
from slam_core.errors import DatasetError, SlamError
from slam_core.io.carmen import is_carmen_log
from slam_core.io.dataset import dataset_facts, open_dataset


class IngestError(Exception):
    """The upload was refused; ``status`` is the HTTP status to answer with."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.message = message


def describe_dataset_error(exc: DatasetError, root: Path) -> str:
    """The reader's message with the file named relative to the dataset root."""
    if exc.file is None:
        return f"invalid dataset: {exc.reason}"
    file_path = Path(exc.file)
    try:
        shown = str(file_path.resolve().relative_to(root.resolve())) or "."
    except ValueError:
        shown = file_path.name
    where = [shown]
    if exc.line is not None:
        where.append(f"line {exc.line}")
    if exc.field is not None:
        where.append(exc.field)
    return f"invalid dataset: {', '.join(where)}: {exc.reason}"


def _facts(raw: dict[str, Any]) -> dict[str, Any]:
    lidar = raw["lidar"]
    return {
        "scans": lidar["scans"],
        "beams": lidar["beams"],
        "lidar_rate_hz": lidar["rate_hz"],
        "duration_s": raw["duration_s"],
        "images": raw["stereo_pairs"],
        "has_ground_truth": raw["has_ground_truth"],
        "path_length_m": raw["odometry_path_length_m"],
        "extent": raw["odometry_extent_m"],
        "warnings": raw["warnings"],
    }


def ingest_archive(
    *,
    archive: Path,
    owner: str,
    name: str,
    sha256: str,
    size: int,
    settings: Settings,
    storage: Storage,
    datasets: DatasetStore,
) -> dict[str, Any]:
    """Unpack and validate ``archive`` (removed afterwards) and register the dataset."""
    unpack_dir = storage.temp_path("unpack")
    try:
        try:
            if is_carmen_log(archive):
                # A CARMEN laser log (plain or gzip) is a dataset by itself.
                kind = "carmen"
                root = unpack_dir / "data"
                root.mkdir(parents=True)
                with archive.open("rb") as fh:
                    suffix = ".log.gz" if fh.read(2) == b"\x1f\x8b" else ".log"
                shutil.move(archive, root / f"carmen{suffix}")
            else:
                kind = sniff_format(archive)
                root = unpack_archive(
                    archive,
                    unpack_dir,
                    max_bytes=settings.max_unpacked_bytes,
                    max_files=settings.max_unpacked_files,
                )
        except ArchiveError as exc:
            raise IngestError(422, f"invalid archive: {exc}") from exc
        finally:
            archive.unlink(missing_ok=True)
        try:
            dataset = open_dataset(root)
            facts = _facts(dataset_facts(dataset))
        except DatasetError as exc:
            raise IngestError(422, describe_dataset_error(exc, root)) from exc
        except SlamError as exc:
            raise IngestError(422, f"invalid dataset: {exc}") from exc
        except (ValueError, IndexError, UnicodeError) as exc:
            # The reader should say DatasetError; a stray parse error is still bad input.
            raise IngestError(422, f"invalid dataset: {type(exc).__name__}: {exc}") from exc
        del dataset

        dataset_id = DatasetStore.new_id()
        final = storage.dataset_data(dataset_id)
        final.parent.mkdir(parents=True, exist_ok=True)
        os.replace(root, final)
        record = {
            "id": dataset_id,
            "owner": owner,
            "name": name,
            "sha256": sha256,
            "size_bytes": size,
            "format": kind,
            "created_at": now_iso(),
            "facts": facts,
        }
        try:
            datasets.register(record)
        except BaseException:
            shutil.rmtree(final.parent, ignore_errors=True)
            raise
        return record
    finally:
        shutil.rmtree(unpack_dir, ignore_errors=True)
        archive.unlink(missing_ok=True)
