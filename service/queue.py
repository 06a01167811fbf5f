"""Enqueueing work by task name: the API never imports the worker's task code or the engine.

Messages carry a job id and a step number, never arrays.
"""

from __future__ import annotations

from typing import Any

from celery import Celery

from service.settings import Settings
from service.stage_table import STAGE_TASKS

# The webhook task is not a stage: it is sent by name from the runner when a job ends.
WEBHOOK = "slam.webhook"


def celery_config(settings: Settings) -> dict[str, Any]:
    """Broker settings shared by the API's producer and the worker app."""
    return {
        "broker_url": settings.redis_url,
        "broker_transport_options": {
            "visibility_timeout": settings.visibility_timeout_s,
            "unacked_restore_interval": settings.restore_interval_s,
            "unacked_restore_throttle": settings.restore_throttle,
        },
        # Ride out a Redis restart while sending the next step.
        "task_publish_retry_policy": {
            "max_retries": 60,
            "interval_start": 0.1,
            "interval_step": 0.5,
            "interval_max": 2.0,
        },
        "broker_connection_retry_on_startup": True,
        "broker_connection_max_retries": None,
        "task_default_queue": settings.queue_name,
        "task_serializer": "json",
        "accept_content": ["json"],
        "task_ignore_result": True,
        "result_backend": None,
    }


class TaskQueue:
    """Sends job steps to the workers through the broker."""

    def __init__(self, app: Celery, queue: str) -> None:
        self.app = app
        self.queue = queue

    @classmethod
    def from_settings(cls, settings: Settings) -> TaskQueue:
        app = Celery("slam-producer")
        app.conf.update(celery_config(settings))
        return cls(app, settings.queue_name)

    def send_step(self, stage: str, job_id: str, step: int, countdown: float | None = None) -> None:
        self.app.send_task(
            STAGE_TASKS[stage], args=[job_id, step], queue=self.queue, countdown=countdown
        )

    def send_webhook(self, job_id: str, attempt: int = 1, countdown: float | None = None) -> None:
        self.app.send_task(WEBHOOK, args=[job_id, attempt], queue=self.queue, countdown=countdown)

    def close(self) -> None:
        self.app.close()
