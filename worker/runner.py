"""Advancing a job by one step, exactly once, whatever dies when.

A job is a sequence of steps, stage after stage (``service.stage_table``: the chunks of
``slam``, the parts of ``texture``, then ``render``). A message says "run step n of job j".

A chained stage runs one step at a time. Under the job's lock (kept alive by a heartbeat
thread) the runner compares n with the record:

- ``n < steps_done``: a duplicate (broker redelivery, a retry). Dropped, after making sure
  the successors were sent: the holder may have died between committing and sending.
- ``n == steps_done``: run it. The stage resumes from the last checkpoint on disk, so a
  step cut short by a kill is simply run again from the same state, and the result is
  the same as if it had never been interrupted.
- then commit (``steps_done = n + 1``, progress), and send step ``n + 1``.

A fanned-out stage (one with a planner) begins when the stage before it commits: the
planner gives its number of parts K, the record says ``stage_step0 = s`` and
``parts_total = K``, and steps s .. s + K - 1 are all sent at once. Each is one part, run
under its own lock (``<job>:part:<step>``) by any worker, writing its own checkpoint, then
marked done in a Redis set; a part already marked is a duplicate. The worker that finds
every part marked takes the job lock and commits the stage (``steps_done = s + K``), then
sends the next stage's step, which merges the parts in their order. A lost message or a
worker killed anywhere in between is repaired as for chained steps: redelivery, the
duplicate check, and the stall sweeper's re-send of step ``steps_done`` (part 0), whose
duplicate re-sends any part neither done nor running.

Cancellation is looked at before and after every step, so it takes effect within one.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Callable
from typing import Any, TypeVar

import redis

from service.eta import eta_all_stages, fan_out_accounts, stage_accounts
from service.jobs_store import (
    TERMINAL_STATES,
    JobState,
    JobStore,
    now_iso,
    overall_progress,
)
from service.metrics import record_step
from service.stage_table import BY_NAME, STAGES
from service.storage import is_storage_full
from service.webhooks import job_finished
from worker import stages as stage_functions
from worker.context import StepResult, WorkerContext, context_from_settings

__all__ = ["LockBusy", "LockLost", "StepResult", "WorkerContext", "advance_job"]
__all__ += ["context_from_settings"]

log = logging.getLogger(__name__)
T = TypeVar("T")

StageStep = Callable[[WorkerContext, dict[str, Any]], StepResult]
PartStep = Callable[[WorkerContext, dict[str, Any], int], StepResult]
Planner = Callable[[WorkerContext, dict[str, Any]], int]

# The stage table's handler names, resolved once (a missing one fails at import).
HANDLERS: dict[str, Callable[..., StepResult]] = {
    s.name: getattr(stage_functions, s.handler) for s in STAGES
}
PLANNERS: dict[str, Planner] = {
    s.name: getattr(stage_functions, s.planner) for s in STAGES if s.planner is not None
}


class LockBusy(Exception):
    """Another worker holds the job's (or the part's) lock."""


class LockLost(Exception):
    """The lock expired while we worked (a stalled heartbeat); our result is discarded."""


class Heartbeat:
    """Extends a lock every ``ttl / 3`` seconds while a step runs."""

    def __init__(self, jobs: JobStore, lock_id: str, token: str, ttl_s: float) -> None:
        self.jobs, self.lock_id, self.token, self.ttl_s = jobs, lock_id, token, ttl_s
        self.ok = True
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, name=f"heartbeat-{lock_id}", daemon=True)

    def _beat(self) -> None:
        while not self._stop.wait(self.ttl_s / 3.0):
            try:
                if not self.jobs.extend_lock(self.lock_id, self.token, self.ttl_s):
                    self.ok = False
                    return
            except Exception:  # Redis restarting: keep trying, the TTL has slack
                log.warning("%s: heartbeat could not reach Redis", self.lock_id)

    def __enter__(self) -> Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


def part_lock_id(job_id: str, step: int) -> str:
    return f"{job_id}:part:{step}"


def in_fan_out(job: dict[str, Any]) -> bool:
    """The job is in a fanned-out stage whose parts are not all committed."""
    stage = BY_NAME.get(job["stage"] or "")
    return (
        stage is not None
        and stage.planner is not None
        and int(job.get("parts_total", 0)) > 0
        and int(job["steps_done"]) == int(job["stage_step0"])
    )


def _is_part(job: dict[str, Any], step: int) -> bool:
    s0 = int(job["stage_step0"])
    return in_fan_out(job) and s0 <= step < s0 + int(job["parts_total"])


def advance_job(
    ctx: WorkerContext, job_id: str, step: int, expected_stage: str | None = None
) -> str:
    """Run step ``step`` of ``job_id`` if it is due; returns what happened (for logs)."""
    job = ctx.jobs.get(job_id)
    if job is not None and _is_part(job, step):
        outcome = _advance_part(ctx, job_id, step)
    else:
        outcome = _advance_chained(ctx, job_id, step, expected_stage)
        if outcome == "part":  # the record moved into a fan-out after the look above
            outcome = _advance_part(ctx, job_id, step)
    if outcome in ("succeeded", "failed", "canceled"):
        job_finished(ctx.jobs, ctx.queue, job_id, outcome)  # metrics and the webhook
    return outcome


def _advance_chained(ctx: WorkerContext, job_id: str, step: int, expected_stage: str | None) -> str:
    token = ctx.jobs.acquire_lock(job_id, ctx.settings.lock_ttl_s)
    if token is None:
        raise LockBusy(job_id)
    try:
        with Heartbeat(ctx.jobs, job_id, token, ctx.settings.lock_ttl_s) as heartbeat:
            outcome, successors = _advance_locked(
                ctx, job_id, step, token, heartbeat, expected_stage
            )
    finally:
        ctx.jobs.release_lock(job_id, token)
    # Sent after the lock is released, so the next worker does not find it taken. Dying
    # right here leaves ``enqueued_step`` behind; the redelivered message of this step
    # then sends the successors (see ``_duplicate``).
    _send(ctx, job_id, successors)
    return outcome


def _send(ctx: WorkerContext, job_id: str, steps: list[tuple[str, int]]) -> None:
    for stage, step in steps:
        ctx.queue.send_step(stage, job_id, step)
    if steps:  # raised once all are out: a partial send is repaired as a whole
        ctx.jobs.raise_counter(job_id, "enqueued_step", max(s for _, s in steps))


def due_steps(ctx: WorkerContext, job: dict[str, Any]) -> tuple[list[tuple[str, int]], int]:
    """The steps that are due now and the highest step number of the whole due set (what
    ``enqueued_step`` reaches once they were all sent)."""
    stage, done = job["stage"] or job["stages"][0], int(job["steps_done"])
    if not in_fan_out(job):
        return [(stage, done)], done
    parts = int(job["parts_total"])
    finished = ctx.jobs.parts_done(job["id"])
    return [(stage, done + p) for p in range(parts) if p not in finished], done + parts - 1


def idle_parts(
    ctx: WorkerContext, job: dict[str, Any], steps: list[tuple[str, int]]
) -> list[tuple[str, int]]:
    """Those of a fanned-out stage's part ``steps`` that no worker is running (unlocked)."""
    return [(s, n) for s, n in steps if not ctx.jobs.is_locked(part_lock_id(job["id"], n))]


def _duplicate(ctx: WorkerContext, job: dict[str, Any]) -> tuple[str, list[tuple[str, int]]]:
    """A step already committed: re-send the successors if they may never have gone out."""
    due, last = due_steps(ctx, job)
    if int(job["enqueued_step"]) < last:
        return "duplicate-resent", due
    return "duplicate", []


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


def _run_guarded(
    ctx: WorkerContext,
    job: dict[str, Any],
    label: str,
    heartbeat: Heartbeat,
    call: Callable[[], T],
) -> T | None:
    """Run a step; None when it failed the job (its message is in the record)."""
    try:
        return call()
    except Exception as exc:
        if not heartbeat.ok:
            raise LockLost(job["id"]) from exc
        if _is_infrastructure(exc):
            raise
        log.exception("job %s: %s failed", job["id"], label)
        stage = job["stage"] or job["stages"][0]
        if is_storage_full(exc):
            _fail(ctx, job, f"{stage} failed: {STORAGE_FULL_JOB} ({exc})")
        else:
            _fail(ctx, job, f"{stage} failed: {exc}")
        return None


def _add_timings(job: dict[str, Any], extra: dict[str, float]) -> dict[str, float]:
    timings = {k: float(v) for k, v in (job.get("timings_s") or {}).items()}
    for k, v in extra.items():
        timings[k] = timings.get(k, 0.0) + v
    return timings


def _triage(ctx: WorkerContext, job_id: str, step: int) -> tuple[str, Any]:
    """What a chained step finds before it runs: ("run", the record) when it is due now,
    else the outcome and the successors to send."""
    job = ctx.jobs.get(job_id)
    if job is None:
        ctx.storage.remove(ctx.storage.job_dir(job_id))  # deleted while queued
        return "deleted", []
    if JobState(job["state"]) in TERMINAL_STATES:
        return "finished", []
    done = int(job["steps_done"])
    if step < done:
        return _duplicate(ctx, job)
    if _is_part(job, step):
        return "part", []
    if step > done or in_fan_out(job):
        log.warning("job %s: step %s arrived before step %s; dropped", job_id, step, done)
        return "ahead", []
    if job["cancel_requested"]:
        _cancel(ctx, job)
        return "canceled", []
    return "run", job


def _advance_locked(
    ctx: WorkerContext,
    job_id: str,
    step: int,
    token: str,
    heartbeat: Heartbeat,
    expected_stage: str | None,
) -> tuple[str, list[tuple[str, int]]]:
    jobs, storage = ctx.jobs, ctx.storage
    verdict, found = _triage(ctx, job_id, step)
    if verdict != "run":
        return verdict, found
    job: dict[str, Any] = found
    stages: list[str] = job["stages"]
    stage: str = job["stage"] or stages[0]
    if expected_stage is not None and stage != expected_stage:
        log.warning("job %s: %s task for a job in stage %s", job_id, expected_stage, stage)
    if job["state"] == JobState.queued:
        stamp = now_iso()
        jobs.update(job_id, state=JobState.running.value, started_at=stamp, stage=stage)
        job.update(state=JobState.running.value, started_at=stamp, stage=stage)

    t0 = time.perf_counter()
    ran = _run_guarded(ctx, job, f"step {step} ({stage})", heartbeat,
                       lambda: _run_step(ctx, job, stage))  # fmt: skip
    if ran is None:
        return "failed", []
    result, parts = ran
    elapsed = time.perf_counter() - t0
    if not heartbeat.ok or not jobs.holds_lock(job_id, token):
        raise LockLost(job_id)
    fields = _step_fields(ctx, job, step, stage, result, parts, elapsed)
    next_stage = fields["stage"]
    if next_stage == "":
        del fields["stage"]
        fields.update(
            state=JobState.succeeded.value, progress=100.0, eta_s=0.0, finished_at=now_iso()
        )
        # logged first: a reader who sees the job succeeded finds every step in its log
        _log_step(ctx, job_id, step, stage, elapsed)
        jobs.update(job_id, **fields)
        storage.remove_checkpoints(job_id)
        return "succeeded", []

    fraction = 0.0 if next_stage != stage else result.stage_fraction
    fields["progress"] = overall_progress(stages, next_stage, fraction)
    fields["eta_s"] = eta_all_stages({**job, **fields})
    jobs.update(job_id, **fields)
    _log_step(ctx, job_id, step, stage, elapsed)

    latest = jobs.get(job_id)
    if latest is None:
        storage.remove(storage.job_dir(job_id))
        return "deleted", []
    if latest["cancel_requested"]:
        _cancel(ctx, latest)
        return "canceled", []
    return "advanced", due_steps(ctx, latest)[0]


def _step_fields(
    ctx: WorkerContext,
    job: dict[str, Any],
    step: int,
    stage: str,
    result: StepResult,
    parts: int,
    elapsed: float,
) -> dict[str, Any]:
    """The record's fields after chained step ``step`` of ``stage`` ran (``stage`` is the
    one the job goes on with, "" when it has ended)."""
    stages: list[str] = job["stages"]
    fields = dict(result.fields)
    fields.update(steps_done=step + 1, compute_s=float(job["compute_s"]) + elapsed)
    fields["timings_s"] = _add_timings(job, result.timings)
    fields.update(
        stage_accounts(job, stage, elapsed, 1.0 if result.stage_done else result.stage_fraction)
    )
    scans = int(fields.get("scans_done", job["scans_done"]) or 0) - int(job["scans_done"] or 0)
    record_step(ctx.jobs.r, stage, elapsed, scans)
    next_stage = _next_stage(stages, stage) if result.stage_done else stage
    if result.stage_done:
        fields.update(stage_step0=step + 1, parts_total=parts, parts_done=0)
        if parts:
            ctx.jobs.clear_parts(job["id"])  # a planner rerun after a kill starts from none
            fields["fan_out_at"] = time.time()
            # what the fanned-out stage had spent before (the parts' wall time adds to it)
            fields["fan_out_base_s"] = float(fields["stage_seconds"].get(next_stage, 0.0))
    fields["stage"] = next_stage
    return fields


def _next_stage(stages: list[str], stage: str) -> str:
    i = stages.index(stage)
    return stages[i + 1] if i + 1 < len(stages) else ""


def _run_step(ctx: WorkerContext, job: dict[str, Any], stage: str) -> tuple[StepResult, int]:
    """A chained step, and when it ends its stage before a fanned-out one, that stage's
    number of parts (planned under the same lock, so a rerun plans the same)."""
    result: StepResult = HANDLERS[stage](ctx, job)
    planner = PLANNERS.get(_next_stage(job["stages"], stage)) if result.stage_done else None
    return result, planner(ctx, job) if planner is not None else 0


def _advance_part(ctx: WorkerContext, job_id: str, step: int) -> str:
    """Run one part of a fanned-out stage under the part's own lock, then, if it was the
    last, commit the stage (under the job lock) and send the next stage's step."""
    lock_id = part_lock_id(job_id, step)
    token = ctx.jobs.acquire_lock(lock_id, ctx.settings.lock_ttl_s)
    if token is None:
        raise LockBusy(lock_id)
    try:
        with Heartbeat(ctx.jobs, lock_id, token, ctx.settings.lock_ttl_s) as heartbeat:
            outcome, resend = _part_locked(ctx, job_id, step, lock_id, token, heartbeat)
    finally:
        ctx.jobs.release_lock(lock_id, token)
    _send(ctx, job_id, resend)
    if outcome in ("part-done", "duplicate", "duplicate-resent"):
        outcome = _join(ctx, job_id) or outcome
    return outcome


def _part_locked(
    ctx: WorkerContext, job_id: str, step: int, lock_id: str, token: str, heartbeat: Heartbeat
) -> tuple[str, list[tuple[str, int]]]:
    jobs, storage = ctx.jobs, ctx.storage
    job = jobs.get(job_id)
    if job is None:
        storage.remove(storage.job_dir(job_id))
        return "deleted", []
    if JobState(job["state"]) in TERMINAL_STATES:
        storage.remove_checkpoints(job_id)  # a part that outlived the job's end
        return "finished", []
    if not _is_part(job, step):  # the stage was committed meanwhile
        return _duplicate(ctx, job) if step < int(job["steps_done"]) else ("ahead", [])
    if job["cancel_requested"]:
        _cancel(ctx, job)
        return "canceled", []
    part = step - int(job["stage_step0"])
    if part in jobs.parts_done(job_id):
        # Only a redelivery or the sweeper sends a done part again: a message of another
        # part may have been lost, so re-send those neither done nor running.
        lost = idle_parts(ctx, job, due_steps(ctx, job)[0])
        return ("duplicate-resent", lost) if lost else ("duplicate", [])

    stage: str = job["stage"]
    t0 = time.perf_counter()
    result: StepResult | None = _run_guarded(ctx, job, f"part {part} of {stage}", heartbeat,
                                             lambda: HANDLERS[stage](ctx, job, part))  # fmt: skip
    if result is None:
        return "failed", []
    elapsed = time.perf_counter() - t0
    if not heartbeat.ok or not jobs.holds_lock(lock_id, token):
        raise LockLost(lock_id)
    if jobs.mark_part_done(job_id, part, _log_entry(step, stage, elapsed)):
        n_done = len(jobs.parts_done(job_id))
        fraction = n_done / int(job["parts_total"])
        jobs.raise_counter(job_id, "parts_done", n_done)
        jobs.raise_counter(job_id, "progress", overall_progress(job["stages"], stage, fraction))
        # The stage's accounts and the ETA move with every part (also what touches the
        # record, so the stall sweeper sees the stage moving). Parts finishing at once may
        # write in either order; the join writes the final figures under the job lock.
        wall = time.time() - float(job.get("fan_out_at") or time.time())
        accounts = fan_out_accounts(job, stage, wall, fraction)
        jobs.update(job_id, **accounts, eta_s=eta_all_stages({**job, **accounts}))
    latest = jobs.get(job_id)
    if latest is None:
        storage.remove(storage.job_dir(job_id))
        return "deleted", []
    if JobState(latest["state"]) in TERMINAL_STATES:
        storage.remove_checkpoints(job_id)  # written after a cancel or a failure
        return "finished", []
    if latest["cancel_requested"]:
        _cancel(ctx, latest)
        return "canceled", []
    return "part-done", []


def _join(ctx: WorkerContext, job_id: str) -> str | None:
    """Commit a fanned-out stage once all its parts are marked; None if not (yet) ours."""
    jobs = ctx.jobs
    job = jobs.get(job_id)
    if job is None or not in_fan_out(job):
        return None
    if len(jobs.parts_done(job_id)) < int(job["parts_total"]):
        return None
    token = jobs.acquire_lock(job_id, ctx.settings.lock_ttl_s)
    if token is None:
        return None  # another worker is joining; if it dies, a redelivery joins again
    successors: list[tuple[str, int]] = []
    try:
        job = jobs.get(job_id)
        if job is None or not in_fan_out(job) or JobState(job["state"]) in TERMINAL_STATES:
            return None
        stages: list[str] = job["stages"]
        stage = job["stage"]
        next_stage = _next_stage(stages, stage)
        s1 = int(job["stage_step0"]) + int(job["parts_total"])
        wall = time.time() - float(job.get("fan_out_at") or time.time())
        fields: dict[str, Any] = {
            "steps_done": s1,
            "stage_step0": s1,
            "stage": next_stage or stage,
            "parts_done": int(job["parts_total"]),
            "timings_s": _add_timings(job, {f"{stage}_wall": wall}),
            **fan_out_accounts(job, stage, wall, 1.0),
        }
        if next_stage == "":
            fields.update(state=JobState.succeeded.value, progress=100.0, finished_at=now_iso())
        else:
            fields["progress"] = overall_progress(stages, next_stage, 0.0)
            fields["eta_s"] = eta_all_stages({**job, **fields})
            successors = [(next_stage, s1)]
        jobs.update(job_id, **fields)
        if next_stage == "":
            ctx.storage.remove_checkpoints(job_id)
    finally:
        jobs.release_lock(job_id, token)
    _send(ctx, job_id, successors)
    return "joined"


def _log_entry(step: int, stage: str, elapsed: float) -> dict[str, Any]:
    return {
        "step": step,
        "stage": stage,
        "worker": f"{socket.gethostname()}:{os.getpid()}",
        "seconds": round(elapsed, 3),
        "at": now_iso(),
    }


def _log_step(ctx: WorkerContext, job_id: str, step: int, stage: str, elapsed: float) -> None:
    ctx.jobs.log_chunk(job_id, _log_entry(step, stage, elapsed))


# A job stopped by a full disk: its checkpoints are removed (room again), the user resubmits.
STORAGE_FULL_JOB = "the storage is full; free space, then submit the job again"


def _is_infrastructure(exc: BaseException) -> bool:
    """Redis trouble is retried, not blamed on the job."""
    return isinstance(exc, redis.RedisError)
