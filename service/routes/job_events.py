"""Server-sent events of a job: its record each time it changes, until it ends.

The web page follows a job over one long request instead of polling: the API looks at the
job's ``updated_at`` in Redis every ``POLL_INTERVAL_S`` (one small read, on the same host
as Redis) and sends the public record when it changed. The stream ends after the job
reaches a terminal state, or after ``STREAM_MAX_S`` (the client reconnects), so no request
stays open forever across deployments and proxies. Browsers' ``EventSource`` cannot send
an ``Authorization`` header, so the page reads this stream with ``fetch``.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator
from typing import Annotated, Any

import redis
from fastapi import APIRouter, Depends
from fastapi.sse import EventSourceResponse, ServerSentEvent
from starlette.concurrency import run_in_threadpool

from service.deps import CurrentOwner, JobStoreDep
from service.jobs_store import TERMINAL_STATES
from service.models import JobPublic
from service.routes.records import JobId, owned

POLL_INTERVAL_S = 0.5
STREAM_MAX_S = 60.0
RETRY_MS = 2000

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])


def owned_job(job_id: JobId, owner: CurrentOwner, jobs: JobStoreDep) -> dict[str, Any]:
    """The job, checked before the stream starts (afterwards no status can be sent)."""
    return owned(jobs, job_id, owner)


@router.get(
    "/{job_id}/events",
    response_class=EventSourceResponse,
    # Errors are JSON (the stream's media type is only for 200).
    responses={
        code: {
            "description": what,
            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/Message"}}},
        }
        for code, what in ((401, "No key, or a wrong one"), (404, "No such job of this key"))
    },
    summary="Follow a job: server-sent events with its record whenever it changes",
    description=(
        "`event: job` carries the job record (as `GET /v1/jobs/{id}`) each time it changes; "
        "`event: end` follows the record of a finished job and closes the stream; "
        "`event: error` says the job database is unreachable (reconnect later). The "
        f"stream also closes after {int(STREAM_MAX_S)} s: reconnect to go on."
    ),
)
async def job_events(
    job: Annotated[dict[str, Any], Depends(owned_job)], jobs: JobStoreDep
) -> AsyncIterator[ServerSentEvent]:
    job_id, owner = job["id"], job["owner"]
    deadline = time.monotonic() + STREAM_MAX_S
    sent_stamp: str | None = None
    current: dict[str, Any] | None = job
    while True:
        if current is None or current.get("owner") != owner:
            yield ServerSentEvent(event="end", data={"detail": f"job {job_id} was deleted"})
            return
        if current.get("updated_at") != sent_stamp:
            sent_stamp = current.get("updated_at")
            public = JobPublic.model_validate(current)
            yield ServerSentEvent(event="job", data=public, id=sent_stamp, retry=RETRY_MS)
        if current["state"] in TERMINAL_STATES:
            yield ServerSentEvent(event="end", data={"state": current["state"]})
            return
        if time.monotonic() > deadline:
            return
        await asyncio.sleep(POLL_INTERVAL_S)
        try:
            current = await run_in_threadpool(jobs.get, job_id)
        except redis.RedisError:
            detail = {"detail": "job database unreachable, retry shortly"}
            yield ServerSentEvent(event="error", data=detail, retry=5000)
            return
