"""Re-sending the next step of a job whose worker died, in seconds rather than minutes.

Late ack and redelivery cover a worker whose pool process dies (its main process
requeues the task at once). When the whole worker dies, its unacked message comes back
only after the broker's visibility timeout (10 minutes). The sweeper does not wait:

- orphaned: the job's lock expired while its claim (set with the lock, removed only by
  release) remains, so the holder died inside a step. Sent again at once: within the
  lock TTL plus one sweep interval of the death.
- unsent: the last step was committed but its successor never sent (the holder died
  between release and send; ``enqueued_step < steps_done``). Sent again.
- lost: sent, unlocked, and its message neither queued nor taken by a worker, in two
  sweeps at least one sweep interval apart (kombu's Redis transport pops a message before
  it records it as taken: a broker restart or a worker killed in between drops it, and no
  visibility timeout brings it back). Sent again within two sweep intervals.
- stalled: unchanged for ``stall_after_s`` and unlocked (a last resort: the broker could
  not be read). Sent again.

A needless re-send is harmless: the step runner drops duplicates (exactly-once steps).
"""

from __future__ import annotations

import logging
import threading
import time
from datetime import UTC, datetime
from typing import Any

from redis.typing import EncodableT, FieldT

from service.jobs_store import TERMINAL_STATES, JobState
from worker.runner import WorkerContext, due_steps, idle_parts, in_fan_out, part_lock_id

log = logging.getLogger(__name__)

SWEEP_LOCK = "slam:sweeper:lock"
# (job id, step) -> when a sweep first found that sent step's message missing
MISSING = "slam:sweeper:missing"


def _orphaned_part(ctx: WorkerContext, job: dict[str, Any]) -> int | None:
    """A part of a fanned-out stage whose worker died inside it (its lock expired, its
    claim remains), or None."""
    if not in_fan_out(job):
        return None
    s0, done = int(job["stage_step0"]), ctx.jobs.parts_done(job["id"])
    for part in range(int(job["parts_total"])):
        if part not in done and ctx.jobs.take_orphan(part_lock_id(job["id"], s0 + part)):
            return part
    return None


def _why_resend(ctx: WorkerContext, job: dict[str, Any], stall_after_s: float) -> str | None:
    job_id = job["id"]
    if ctx.jobs.take_orphan(job_id):
        return "its worker died during a step"
    part = _orphaned_part(ctx, job)
    if part is not None:  # step steps_done (part 0), run or as a duplicate, re-sends it
        return f"its worker died during part {part}"
    if ctx.jobs.is_locked(job_id):
        return None  # a step is running (its heartbeat keeps the lock)
    age = (datetime.now(UTC) - datetime.fromisoformat(job["updated_at"])).total_seconds()
    # Past one lock TTL, a holder that committed has had ample time to send.
    if int(job["enqueued_step"]) < int(job["steps_done"]) and age > ctx.settings.lock_ttl_s:
        return "the next step was never sent"
    if age >= stall_after_s:
        return f"no progress for {age:.0f} s"
    return None


def _unaccounted(ctx: WorkerContext, job: dict[str, Any]) -> list[tuple[str, int]]:
    """The job's due steps that were sent and are not running (unlocked): each must have
    a message in the broker."""
    due, last = due_steps(ctx, job)
    if int(job["enqueued_step"]) < last:
        return []  # not all sent yet: the "never sent" rule's case
    if in_fan_out(job):
        return idle_parts(ctx, job, due)
    return [] if ctx.jobs.is_locked(job["id"]) else due


def _lost(ctx: WorkerContext, jobs: list[dict[str, Any]]) -> dict[str, list[tuple[str, int]]]:
    """Per job, its sent steps whose messages the broker has not held for at least one
    sweep interval (found missing then and now; a message between a worker's pop and its
    record is missing for microseconds)."""
    held = ctx.queue.steps_in_broker()
    if held is None:
        return {}
    now = time.time()
    seen = {k: float(v) for k, v in ctx.jobs.r.hgetall(MISSING).items()}
    missing: dict[FieldT, EncodableT] = {}  # what the hash holds after this sweep
    lost: dict[str, list[tuple[str, int]]] = {}
    for job in jobs:
        for stage, step in _unaccounted(ctx, job):
            if (job["id"], step) in held:
                continue
            key = f"{job['id']}:{step}"
            since = missing[key] = seen.get(key, now)
            if now - since >= ctx.settings.sweep_interval_s:
                lost.setdefault(job["id"], []).append((stage, step))
                del missing[key]  # re-sent now; missing again later counts afresh
    pipe = ctx.jobs.r.pipeline()
    pipe.delete(MISSING)
    if missing:
        pipe.hset(MISSING, mapping=missing)
    pipe.execute()
    return lost


def sweep_stalled(ctx: WorkerContext, stall_after_s: float) -> list[str]:
    """Send the due step of every orphaned, unsent, lost or stalled active job; returns
    their ids."""
    jobs = []
    for job_id in ctx.jobs.active_ids():
        job = ctx.jobs.get(job_id)
        if job is None or JobState(job["state"]) in TERMINAL_STATES:
            ctx.jobs.forget_active(job_id)
            continue
        jobs.append(job)
    lost = _lost(ctx, jobs) if jobs else {}
    resent = []
    for job in jobs:
        job_id = job["id"]
        why = _why_resend(ctx, job, stall_after_s)
        step = int(job["steps_done"])
        sends = [(job["stage"] or job["stages"][0], step)]
        if why is None and job_id in lost:
            why, sends = "its step's message was lost from the broker", lost[job_id]
        if why is None:
            continue
        ctx.jobs.update(job_id)  # touch: at most one stall re-send per stall period
        for stage, n in sends:
            ctx.queue.send_step(stage, job_id, n)
        ctx.jobs.raise_counter(job_id, "enqueued_step", max(n for _, n in sends))
        log.warning(
            "job %s: %s; step %s sent again", job_id, why, ", ".join(str(n) for _, n in sends)
        )
        resent.append(job_id)
    return resent


class Sweeper(threading.Thread):
    """Runs :func:`sweep_stalled` every ``interval_s``; one worker at a time does it."""

    def __init__(self, ctx: WorkerContext, interval_s: float, stall_after_s: float) -> None:
        super().__init__(name="slam-sweeper", daemon=True)
        self.ctx = ctx
        self.interval_s = interval_s
        self.stall_after_s = stall_after_s
        self.stopped = threading.Event()

    def run(self) -> None:
        while not self.stopped.wait(self.interval_s):
            try:
                ttl_ms = max(1, int(self.interval_s * 900))
                if self.ctx.jobs.r.set(SWEEP_LOCK, "1", nx=True, px=ttl_ms):
                    sweep_stalled(self.ctx, self.stall_after_s)
            except Exception:  # Redis restarting, say: try again next round
                log.exception("stall sweep failed")
