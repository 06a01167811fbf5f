"""JSON logs (structlog) for the API and the workers, one object per line, carrying the
request id (API) and the job id, step and stage (workers) of the work at hand.

Every stdlib logger (uvicorn, Celery, ``logging.getLogger(__name__)`` in the modules) goes
through the same JSON formatter, so the ids bound with ``bind_contextvars`` appear on all.
"""

from __future__ import annotations

import logging
import re
import sys
import time

import structlog
from starlette.types import Message, Receive, Scope, Send

from service.asgi import HttpMiddleware, request_id_of

_JOB_PATH = re.compile(r"^/v1/jobs/([A-Za-z0-9_-]{1,64})")
log = structlog.get_logger("service.request")


def configure_logging(process: str, level: int = logging.INFO) -> None:
    """JSON lines on stderr for this process (``process``: "api" or "worker")."""
    shared: list[structlog.types.Processor] = [
        structlog.contextvars.merge_contextvars,
        structlog.stdlib.add_log_level,
        structlog.stdlib.add_logger_name,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
        lambda _, __, event: {**event, "process": process},
    ]
    structlog.configure(
        processors=[*shared, structlog.stdlib.ProcessorFormatter.wrap_for_formatter],
        logger_factory=structlog.stdlib.LoggerFactory(),
        wrapper_class=structlog.stdlib.BoundLogger,
        cache_logger_on_first_use=True,
    )
    formatter = structlog.stdlib.ProcessorFormatter(
        foreign_pre_chain=shared,
        processors=[
            structlog.stdlib.ProcessorFormatter.remove_processors_meta,
            structlog.processors.format_exc_info,
            structlog.processors.JSONRenderer(),
        ],
    )
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(formatter)
    root = logging.getLogger()
    root.handlers = [handler]
    root.setLevel(level)
    # uvicorn and Celery set up handlers of their own: send theirs through ours instead.
    for name in ("uvicorn", "uvicorn.error", "celery", "celery.task", "celery.worker"):
        logging.getLogger(name).handlers = []
        logging.getLogger(name).propagate = True
    # One line per request comes from RequestIdMiddleware, with the request id on it.
    logging.getLogger("uvicorn.access").disabled = True


class RequestIdMiddleware(HttpMiddleware):
    """Takes the client's ``X-Request-ID`` (or makes one), binds it to the logs of the
    request, echoes it in the response, and logs the request once it is answered."""

    async def http(self, scope: Scope, receive: Receive, send: Send) -> None:
        request_id = request_id_of(scope)
        scope.setdefault("state", {})["request_id"] = request_id  # the catch-all names it
        status = 500
        began = time.perf_counter()

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
                headers = [(k, v) for k, v in message.get("headers", []) if k != b"x-request-id"]
                headers.append((b"x-request-id", request_id.encode("latin-1")))
                message = {**message, "headers": headers}
            await send(message)

        structlog.contextvars.clear_contextvars()
        structlog.contextvars.bind_contextvars(request_id=request_id)
        job = _JOB_PATH.match(str(scope.get("path", "")))
        if job is not None:  # bound here: the route runs in a thread with a copy of these
            structlog.contextvars.bind_contextvars(job_id=job.group(1))
        try:
            await self.app(scope, receive, send_with_id)
        finally:
            log.info(
                "request",
                method=scope.get("method"),
                path=scope.get("path"),
                status=status,
                duration_ms=round(1000 * (time.perf_counter() - began), 1),
            )
            structlog.contextvars.clear_contextvars()
