"""Thin, explicitly named tasks: they take a job id and a step number and call the runner."""

from __future__ import annotations

import logging

import redis
import structlog
from celery import Task

from service.queue import RENDER, RUN_CHUNK, TEXTURE_CHUNK, WEBHOOK
from service.webhooks import send_webhook
from worker.app import celery_app
from worker.runner import LockBusy, LockLost, advance_job, context_from_settings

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


@celery_app.task(name=RUN_CHUNK, bind=True, max_retries=None)
def run_chunk(self: Task, job_id: str, step: int) -> str:
    """Run the next bounded number of scans of a job and checkpoint the engine."""
    return _advance(self, job_id, step, "slam")


@celery_app.task(name=TEXTURE_CHUNK, bind=True, max_retries=None)
def texture_chunk(self: Task, job_id: str, step: int) -> str:
    """Texture the map with the next images (stage not in the default list yet)."""
    return _advance(self, job_id, step, "texture")


@celery_app.task(name=RENDER, bind=True, max_retries=None)
def render(self: Task, job_id: str, step: int) -> str:
    """Write the artefacts of the finished run."""
    return _advance(self, job_id, step, "render")


@celery_app.task(name=WEBHOOK, bind=True, max_retries=None)
def webhook(self: Task, job_id: str, attempt: int = 1) -> str:
    """Call a finished job's webhook once; a failure schedules the next attempt."""
    ctx = context_from_settings(self.app)
    structlog.contextvars.bind_contextvars(job_id=job_id, task="webhook", attempt=attempt)
    outcome = send_webhook(ctx.jobs, ctx.queue, ctx.settings, job_id, attempt)
    log.info("job %s: webhook attempt %s: %s", job_id, attempt, outcome)
    return outcome
