"""Thin, explicitly named tasks, one per row of the stage table (plus the webhook): they take
a job id and a step number and call the runner."""

from __future__ import annotations

import logging

import redis
import structlog
from celery import Task

from service.queue import WEBHOOK
from service.stage_table import STAGES, Stage
from service.webhooks import send_webhook
from worker.app import celery_app
from worker.context import context_from_settings
from worker.runner import LockBusy, LockLost, advance_job

log = logging.getLogger(__name__)


def _advance(task: Task, job_id: str, step: int, stage: str) -> str:
    ctx = context_from_settings(task.app)
    structlog.contextvars.clear_contextvars()
    structlog.contextvars.bind_contextvars(job_id=job_id, step=step, stage=stage)
    try:
        return advance_job(ctx, job_id, step, expected_stage=stage)
    except LockBusy:
        # Another worker holds the job (or died holding it: the lock expires after its
        # TTL). Come back later; the index checks drop this message if it is stale.
        raise task.retry(
            countdown=min(5.0, ctx.settings.lock_heartbeat_s), max_retries=None
        ) from None
    except LockLost:
        log.warning("job %s: lock lost during step %s; another worker carries on", job_id, step)
        return "lock-lost"
    except redis.RedisError as exc:
        raise task.retry(countdown=2.0, max_retries=None, exc=exc) from exc


def _register(stage: Stage) -> Task:
    def run_step(self: Task, job_id: str, step: int) -> str:
        return _advance(self, job_id, step, stage.name)

    run_step.__doc__ = f"Run one step of a job's {stage.name} stage."
    task: Task = celery_app.task(name=stage.task, bind=True, max_retries=None)(run_step)
    return task


TASKS: dict[str, Task] = {stage.name: _register(stage) for stage in STAGES}


@celery_app.task(name=WEBHOOK, bind=True, max_retries=None)
def webhook(self: Task, job_id: str, attempt: int = 1) -> str:
    """Call a finished job's webhook once; a failure schedules the next attempt."""
    ctx = context_from_settings(self.app)
    structlog.contextvars.bind_contextvars(job_id=job_id, task="webhook", attempt=attempt)
    outcome = send_webhook(ctx.jobs, ctx.queue, ctx.settings, job_id, attempt)
    log.info("job %s: webhook attempt %s: %s", job_id, attempt, outcome)
    return outcome
