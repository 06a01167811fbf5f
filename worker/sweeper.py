"""Re-sending the next step of a stalled job.

Late ack and redelivery cover a worker that dies while it holds a task. One gap remains
in the Redis transport: a message popped from the queue by a worker that is killed before
it records the message as unacknowledged is gone. A job whose record has not changed for
``stall_after_s`` and whose lock nobody holds is therefore given its next step again. A
needless re-send is harmless: the step runner drops duplicates.
"""

from __future__ import annotations

import logging
import threading
from datetime import UTC, datetime

from service.jobs_store import TERMINAL_STATES, JobState
from worker.runner import WorkerContext

log = logging.getLogger(__name__)

SWEEP_LOCK = "slam:sweeper:lock"


def sweep_stalled(ctx: WorkerContext, stall_after_s: float) -> list[str]:
    """Send the due step of every stalled active job; returns their ids."""
    resent = []
    now = datetime.now(UTC)
    for job_id in ctx.jobs.active_ids():
        job = ctx.jobs.get(job_id)
        if job is None or JobState(job["state"]) in TERMINAL_STATES:
            ctx.jobs.forget_active(job_id)
            continue
        if ctx.jobs.is_locked(job_id):
            continue  # a step is running (its heartbeat keeps the lock)
        age = (now - datetime.fromisoformat(job["updated_at"])).total_seconds()
        if age < stall_after_s:
            continue
        step = int(job["steps_done"])
        stage = job["stage"] or job["stages"][0]
        ctx.jobs.update(job_id)  # touch: at most one re-send per stall period
        ctx.queue.send_step(stage, job_id, step)
        ctx.jobs.raise_counter(job_id, "enqueued_step", step)
        log.warning("job %s: no progress for %.0f s; step %s sent again", job_id, age, step)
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
