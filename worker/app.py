"""The one Celery app of the workers: ``celery -A worker.app worker``.

Chunk tasks are acknowledged late and requeued when the process running them dies
(``task_reject_on_worker_lost``); each worker process reserves one task at a time, so a
killed worker loses at most the chunk it was running, which restarts from the last
checkpoint.
"""

from __future__ import annotations

from typing import Any

from celery import Celery
from celery.signals import setup_logging, worker_ready

from service.jobs_store import JobStore, redis_client
from service.logs import configure_logging
from service.queue import TaskQueue, celery_config
from service.settings import Settings, get_settings
from service.storage import Storage
from worker.context import WorkerContext
from worker.liveness import LivenessFile
from worker.sweeper import Sweeper


def make_celery(settings: Settings) -> Celery:
    app = Celery("slam", include=["worker.tasks"])
    app.conf.update(celery_config(settings))
    app.conf.update(
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        task_acks_on_failure_or_timeout=True,
        worker_prefetch_multiplier=1,
        worker_cancel_long_running_tasks_on_connection_loss=False,
        worker_send_task_events=False,
        worker_hijack_root_logger=False,
    )
    app.steps["consumer"].add(LivenessFile)
    return app


celery_app = make_celery(get_settings())


@setup_logging.connect
def _json_logs(**_: Any) -> None:
    """JSON lines (service.logs) instead of Celery's own log setup."""
    configure_logging("worker")


@worker_ready.connect
def _start_sweeper(sender: Any = None, **_: Any) -> None:
    """In the worker's main process (after the pool has forked): the stall sweeper."""
    settings = get_settings()
    ctx = WorkerContext(
        settings=settings,
        storage=Storage(settings.storage_root),
        jobs=JobStore(redis_client(settings.redis_url)),
        queue=TaskQueue.from_settings(settings),
    )
    Sweeper(ctx, settings.sweep_interval_s, settings.stall_after_s).start()
