"""What a stage step is handed and what it reports (shared by ``worker.runner``, which calls
the steps, and ``worker.stages``, which implements them)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from service.jobs_store import JobStore, redis_client
from service.queue import TaskQueue
from service.settings import Settings, get_settings
from service.storage import Storage


@dataclass
class StepResult:
    """What a stage step reports: whether its stage is finished, record fields, and seconds
    to add to the job's per-stage timings (``timings_s`` of the record and the summary)."""

    stage_done: bool
    fields: dict[str, Any] = field(default_factory=dict)
    stage_fraction: float = 1.0
    timings: dict[str, float] = field(default_factory=dict)


@dataclass
class WorkerContext:
    settings: Settings
    storage: Storage
    jobs: JobStore
    queue: TaskQueue


_CONTEXT: WorkerContext | None = None


def context_from_settings(celery_app: Any = None) -> WorkerContext:
    """One context per worker process (Redis connection pool, producer)."""
    global _CONTEXT
    if _CONTEXT is None:
        settings = get_settings()
        queue = (
            TaskQueue(celery_app, settings.queue_name)
            if celery_app is not None
            else TaskQueue.from_settings(settings)
        )
        _CONTEXT = WorkerContext(
            settings=settings,
            storage=Storage(settings.storage_root),
            jobs=JobStore(redis_client(settings.redis_url)),
            queue=queue,
        )
    return _CONTEXT


def chunks_for(n_scans: int, chunk_scans: int) -> int:
    return max(1, math.ceil(n_scans / chunk_scans))
