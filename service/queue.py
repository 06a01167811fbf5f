"""Enqueueing work by task name: the API never imports the worker's task code or the engine.

Messages carry a job id and a step number, never arrays.
"""

from __future__ import annotations

import base64
import json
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

    def steps_in_broker(self) -> set[tuple[str, int]] | None:
        """(job id, step) of every step message the broker holds: waiting in the queue, or
        taken by a worker and not yet acknowledged (running, or held for its countdown).
        None when the broker is not Redis (nothing to read).

        A step that was sent and is in neither place was lost: kombu's Redis transport
        pops a message (BRPOP) before it records it as unacknowledged, so a broker restart
        in between drops it, and neither a redelivery nor a visibility timeout brings it
        back."""
        with self.app.connection_for_read() as conn:
            if conn.transport.driver_type != "redis":
                return None
            channel: Any = conn.default_channel
            client = channel.client
            # one list per priority level (the queue's own name for level 0), and the
            # hash of taken messages, each stored as [message, exchange, routing key]
            keys = {channel._q_for_pri(self.queue, level) for level in channel.priority_steps}
            raws = [json.loads(m) for key in sorted(keys) for m in client.lrange(key, 0, -1)]
            raws += [json.loads(v)[0] for v in client.hvals(channel.unacked_key)]
        steps = (_step_of(m) for m in raws)
        return {s for s in steps if s is not None}

    def send_webhook(self, job_id: str, attempt: int = 1, countdown: float | None = None) -> None:
        self.app.send_task(WEBHOOK, args=[job_id, attempt], queue=self.queue, countdown=countdown)

    def close(self) -> None:
        self.app.close()


_STEP_TASKS = frozenset(STAGE_TASKS.values())


def _step_of(message: dict[str, Any]) -> tuple[str, int] | None:
    """The (job id, step) a broker message carries, if it is a stage step's."""
    try:
        if message["headers"]["task"] not in _STEP_TASKS:
            return None
        body = message["body"]
        if message["properties"].get("body_encoding") == "base64":
            body = base64.b64decode(body)
        args = json.loads(body)[0]
        return str(args[0]), int(args[1])
    except (KeyError, IndexError, TypeError, ValueError):
        return None  # not a message of ours
