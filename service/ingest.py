"""From a received upload to a registered dataset: stage, validate, register.

Staging (unpacking an archive, or placing a CARMEN log) streams in fixed blocks in the
API process. Validation runs the core's reader, which holds a whole dataset's arrays, in
a child process with an address-space limit (``ingest_memory_bytes``), so the API's own
memory does not grow with what an upload contains. At most ``max_concurrent_ingests``
run at once per API process (:class:`IngestSlots`; the route answers 429 past that).

Every step works under ``tmp/`` of the storage root; only a dataset that passed the
reader is renamed into ``datasets/`` and then registered, so a refused upload leaves
nothing behind. Refusals are the core's own errors (``DatasetError``, ``ArchiveError``),
which the API's one handler answers with 422.
"""

from __future__ import annotations

import multiprocessing
import os
import resource
import shutil
import threading
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from service.datasets_store import DatasetStore
from service.jobs_store import now_iso
from service.settings import Settings
from service.storage import Storage
from slam_core.errors import DatasetError
from slam_core.io.dataset import dataset_facts, open_dataset, stage_upload
from slam_core.profiles import dataset_profile


class IngestSlots:
    """A non-blocking counter of the ingests running in this process."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self._sem = threading.BoundedSemaphore(limit)

    @contextmanager
    def take(self) -> Any:
        """Yields True with a slot held, or False when all are taken (nothing held)."""
        got = self._sem.acquire(blocking=False)
        try:
            yield got
        finally:
            if got:
                self._sem.release()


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


def _limit_memory(memory_bytes: int) -> None:
    """In each child, once: the address-space limit (a bigger read gets MemoryError)."""
    resource.setrlimit(resource.RLIMIT_AS, (memory_bytes, memory_bytes))


def validate_dataset(root: str) -> dict[str, Any]:
    """In the child: read the dataset with the core's reader; return its facts."""
    try:
        dataset = open_dataset(root)
        facts = _facts(dataset_facts(dataset))
        facts["profile"] = dataset_profile(dataset).to_json()  # what 'auto' picks for it
        return facts
    except MemoryError:
        limit = resource.getrlimit(resource.RLIMIT_AS)[0]
        raise DatasetError(f"needs more than {limit >> 20} MiB of memory to read") from None


class Validator:
    """Child processes that read datasets; each is replaced after a few datasets, so memory
    a big one left fragmented goes back to the system."""

    TASKS_PER_CHILD = 8

    def __init__(self, workers: int, memory_bytes: int) -> None:
        self.workers = workers
        self.memory_bytes = memory_bytes
        self._lock = threading.Lock()
        self._pool: ProcessPoolExecutor | None = None

    def _executor(self) -> ProcessPoolExecutor:
        with self._lock:
            if self._pool is None:
                self._pool = ProcessPoolExecutor(
                    self.workers,
                    mp_context=multiprocessing.get_context("spawn"),
                    initializer=_limit_memory,
                    initargs=(self.memory_bytes,),
                    max_tasks_per_child=self.TASKS_PER_CHILD,
                )
            return self._pool

    def facts(self, root: Path) -> dict[str, Any]:
        pool = self._executor()
        try:
            return pool.submit(validate_dataset, str(root)).result()
        except BrokenProcessPool:
            # The child died (killed by the kernel, or a crash in a native reader): the
            # pool is unusable now, so the next ingest gets a new one.
            with self._lock:
                if self._pool is pool:
                    self._pool = None
            pool.shutdown(wait=False)
            raise DatasetError(
                "the dataset reader died while reading this dataset (out of memory?)"
            ) from None

    def close(self) -> None:
        with self._lock:
            if self._pool is not None:
                self._pool.shutdown(wait=False, cancel_futures=True)
                self._pool = None


class Ingester:
    """What an API process holds for ingests: the slots and the validating children."""

    def __init__(self, settings: Settings) -> None:
        self.slots = IngestSlots(settings.max_concurrent_ingests)
        self.validator = Validator(settings.max_concurrent_ingests, settings.ingest_memory_bytes)


def _tree_bytes(root: Path) -> int:
    return sum(
        (Path(folder) / name).stat().st_size for folder, _, names in os.walk(root) for name in names
    )


def ingest_upload(
    *,
    upload: Path,
    owner: str,
    name: str,
    sha256: str,
    size: int,
    settings: Settings,
    storage: Storage,
    datasets: DatasetStore,
    validator: Validator,
) -> dict[str, Any]:
    """Stage and validate ``upload`` (removed afterwards) and register the dataset."""
    unpack_dir = storage.temp_path("unpack")
    try:
        try:
            kind, root = stage_upload(
                upload,
                unpack_dir,
                max_bytes=settings.max_unpacked_bytes,
                max_files=settings.max_unpacked_files,
            )
        finally:
            upload.unlink(missing_ok=True)
        try:
            facts = validator.facts(root)
        except DatasetError as exc:
            raise exc.relative_to(root) from None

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
            "stored_bytes": _tree_bytes(final),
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
        upload.unlink(missing_ok=True)
