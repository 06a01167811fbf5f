"""Re-sending the next step of a job whose worker died, in seconds rather than minutes.

Late ack and redelivery cover a worker whose pool process dies (its main process
requeues the task at once). When the whole worker dies, its unacked message comes back
only after the broker's visibility timeout (10 minutes). The sweeper does not wait:

- orphaned: the job's lock expired while its claim (set with the lock, removed only by
  release) remains, so the holder died inside a step. Sent again at once: within the
  lock TTL plus one sweep interval of the death.
- unsent: the last step was committed but its successor never sent (the holder died
  between release and send; ``enqueued_step < steps_done``). Sent again.
- stalled: unchanged for ``stall_after_s`` and unlocked (a message popped by a worker
  killed before it recorded it as unacknowledged). Sent again.

A needless re-send is harmless: the step runner drops duplicates (exactly-once steps).
"""

from __future__ import annotations

import logging
import threading
from datetime import UTC, datetime
from typing import Any

from service.jobs_store import TERMINAL_STATES, JobState
from worker.runner import WorkerContext, in_fan_out, part_lock_id

log = logging.getLogger(__name__)

SWEEP_LOCK = "slam:sweeper:lock"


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


def sweep_stalled(ctx: WorkerContext, stall_after_s: float) -> list[str]:
    """Send the due step of every orphaned, unsent or stalled active job; returns their ids."""
    resent = []
    for job_id in ctx.jobs.active_ids():
        job = ctx.jobs.get(job_id)
        if job is None or JobState(job["state"]) in TERMINAL_STATES:
            ctx.jobs.forget_active(job_id)
            continue
        why = _why_resend(ctx, job, stall_after_s)
        if why is None:
            continue
        step = int(job["steps_done"])
        stage = job["stage"] or job["stages"][0]
        ctx.jobs.update(job_id)  # touch: at most one stall re-send per stall period
        ctx.queue.send_step(stage, job_id, step)
        ctx.jobs.raise_counter(job_id, "enqueued_step", step)
        log.warning("job %s: %s; step %s sent again", job_id, why, step)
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
