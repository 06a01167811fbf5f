"""Advancing a job by one step, exactly once, whatever dies when.

A job is a sequence of steps (the chunks of the ``slam`` stage, then ``render``; later
``texture`` in between). A message says "run step n of job j". Under the job's lock
(kept alive by a heartbeat thread) the runner compares n with the record:

- ``n < steps_done``: a duplicate (broker redelivery, a retry). Dropped, after making sure
  the successor was sent: the holder may have died between committing and sending.
- ``n == steps_done``: run it. The stage resumes from the last checkpoint on disk, so a
  step cut short by a kill is simply run again from the same state, and the result is
  the same as if it had never been interrupted.
- then commit (``steps_done = n + 1``, progress), and send step ``n + 1``.

Cancellation is looked at before and after every step, so it takes effect within one.
"""

from __future__ import annotations

import logging
import math
import os
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Protocol

from service.eta import eta_all_stages, stage_accounts
from service.jobs_store import (
    TERMINAL_STATES,
    JobState,
    JobStore,
    now_iso,
    overall_progress,
    redis_client,
)
from service.metrics import record_step
from service.queue import TaskQueue
from service.settings import Settings, get_settings
from service.storage import Storage
from service.webhooks import job_finished

log = logging.getLogger(__name__)


class LockBusy(Exception):
    """Another worker holds the job's lock."""


class LockLost(Exception):
    """The lock expired while we worked (a stalled heartbeat); our result is discarded."""


@dataclass
class StepResult:
    """What a stage step reports: whether its stage is finished, and record fields."""

    stage_done: bool
    fields: dict[str, Any] = field(default_factory=dict)
    stage_fraction: float = 1.0


class StageStep(Protocol):
    def __call__(self, ctx: WorkerContext, job: dict[str, Any]) -> StepResult: ...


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


class Heartbeat:
    """Extends the job lock every ``ttl / 3`` seconds while a step runs."""

    def __init__(self, jobs: JobStore, job_id: str, token: str, ttl_s: float) -> None:
        self.jobs, self.job_id, self.token, self.ttl_s = jobs, job_id, token, ttl_s
        self.ok = True
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, name=f"heartbeat-{job_id}", daemon=True)

    def _beat(self) -> None:
        while not self._stop.wait(self.ttl_s / 3.0):
            try:
                if not self.jobs.extend_lock(self.job_id, self.token, self.ttl_s):
                    self.ok = False
                    return
            except Exception:  # Redis restarting: keep trying, the TTL has slack
                log.warning("job %s: heartbeat could not reach Redis", self.job_id)

    def __enter__(self) -> Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


def _stage_steps() -> dict[str, StageStep]:
    from worker import stages

    return {"slam": stages.slam_chunk, "texture": stages.texture_chunk, "render": stages.render}


def advance_job(
    ctx: WorkerContext, job_id: str, step: int, expected_stage: str | None = None
) -> str:
    """Run step ``step`` of ``job_id`` if it is due; returns what happened (for logs)."""
    token = ctx.jobs.acquire_lock(job_id, ctx.settings.lock_ttl_s)
    if token is None:
        raise LockBusy(job_id)
    try:
        with Heartbeat(ctx.jobs, job_id, token, ctx.settings.lock_ttl_s) as heartbeat:
            outcome, successor = _advance_locked(
                ctx, job_id, step, token, heartbeat, expected_stage
            )
    finally:
        ctx.jobs.release_lock(job_id, token)
    # Sent after the lock is released, so the next worker does not find it taken. Dying
    # right here leaves ``enqueued_step`` behind ``steps_done``; the redelivered message
    # of this step then sends the successor (see ``_advance_locked``).
    if successor is not None:
        _send(ctx, job_id, *successor)
    if outcome in ("succeeded", "failed", "canceled"):
        job_finished(ctx.jobs, ctx.queue, job_id, outcome)
    return outcome


def _send(ctx: WorkerContext, job_id: str, stage: str, step: int) -> None:
    ctx.queue.send_step(stage, job_id, step)
    ctx.jobs.raise_counter(job_id, "enqueued_step", step)


def _cancel(ctx: WorkerContext, job: dict[str, Any]) -> None:
    # Checkpoints first: dying in between leaves cancel_requested set, so the redelivered
    # step cancels again; a job shown canceled never has checkpoints left.
    ctx.storage.remove_checkpoints(job["id"])
    ctx.jobs.update(job["id"], state=JobState.canceled.value, finished_at=now_iso(), eta_s=None)


def _fail(ctx: WorkerContext, job: dict[str, Any], message: str) -> None:
    ctx.jobs.update(
        job["id"], state=JobState.failed.value, error=message, finished_at=now_iso(), eta_s=None
    )
    ctx.storage.remove_checkpoints(job["id"])


def _advance_locked(
    ctx: WorkerContext,
    job_id: str,
    step: int,
    token: str,
    heartbeat: Heartbeat,
    expected_stage: str | None,
) -> tuple[str, tuple[str, int] | None]:
    jobs, storage = ctx.jobs, ctx.storage
    job = jobs.get(job_id)
    if job is None:
        storage.remove(storage.job_dir(job_id))  # deleted while queued
        return "deleted", None
    if JobState(job["state"]) in TERMINAL_STATES:
        return "finished", None
    done = int(job["steps_done"])
    if step < done:
        if int(job["enqueued_step"]) < done:
            return "duplicate-resent", (job["stage"], done)
        return "duplicate", None
    if step > done:
        log.warning("job %s: step %s arrived before step %s; dropped", job_id, step, done)
        return "ahead", None
    if job["cancel_requested"]:
        _cancel(ctx, job)
        return "canceled", None

    stages: list[str] = job["stages"]
    stage: str = job["stage"] or stages[0]
    if expected_stage is not None and stage != expected_stage:
        log.warning("job %s: %s task for a job in stage %s", job_id, expected_stage, stage)
    if job["state"] == JobState.queued:
        stamp = now_iso()
        jobs.update(job_id, state=JobState.running.value, started_at=stamp, stage=stage)
        job.update(state=JobState.running.value, started_at=stamp, stage=stage)

    steps = _stage_steps()
    t0 = time.perf_counter()
    try:
        result = steps[stage](ctx, job)
    except Exception as exc:
        if not heartbeat.ok:
            raise LockLost(job_id) from exc
        if _is_infrastructure(exc):
            raise
        log.exception("job %s: step %s (%s) failed", job_id, step, stage)
        _fail(ctx, job, f"{stage} failed: {exc}")
        return "failed", None
    elapsed = time.perf_counter() - t0
    if not heartbeat.ok or not jobs.holds_lock(job_id, token):
        raise LockLost(job_id)

    fields = dict(result.fields)
    compute_s = float(job["compute_s"]) + elapsed
    fields.update(steps_done=step + 1, compute_s=compute_s)
    fields.update(
        stage_accounts(job, stage, elapsed, 1.0 if result.stage_done else result.stage_fraction)
    )
    scans = int(fields.get("scans_done", job["scans_done"]) or 0) - int(job["scans_done"] or 0)
    record_step(jobs.r, stage, elapsed, scans)
    next_stage = stage
    if result.stage_done:
        i = stages.index(stage)
        next_stage = stages[i + 1] if i + 1 < len(stages) else ""
        fields["stage_step0"] = step + 1
    if next_stage == "":
        fields.update(
            state=JobState.succeeded.value,
            progress=100.0,
            eta_s=0.0,
            finished_at=now_iso(),
        )
        jobs.update(job_id, **fields)
        storage.remove_checkpoints(job_id)
        _log_step(ctx, job_id, step, stage, elapsed)
        return "succeeded", None

    fraction = 0.0 if next_stage != stage else result.stage_fraction
    fields["stage"] = next_stage
    fields["progress"] = overall_progress(stages, next_stage, fraction)
    fields["eta_s"] = eta_all_stages({**job, **fields})
    jobs.update(job_id, **fields)
    _log_step(ctx, job_id, step, stage, elapsed)

    latest = jobs.get(job_id)
    if latest is None:
        storage.remove(storage.job_dir(job_id))
        return "deleted", None
    if latest["cancel_requested"]:
        _cancel(ctx, latest)
        return "canceled", None
    return "advanced", (next_stage, step + 1)


def _log_step(ctx: WorkerContext, job_id: str, step: int, stage: str, elapsed: float) -> None:
    ctx.jobs.log_chunk(
        job_id,
        {
            "step": step,
            "stage": stage,
            "worker": f"{socket.gethostname()}:{os.getpid()}",
            "seconds": round(elapsed, 3),
            "at": now_iso(),
        },
    )


def _is_infrastructure(exc: BaseException) -> bool:
    """Redis trouble is retried, not blamed on the job."""
    import redis

    return isinstance(exc, redis.RedisError)


def chunks_for(n_scans: int, chunk_scans: int) -> int:
    return max(1, math.ceil(n_scans / chunk_scans))
