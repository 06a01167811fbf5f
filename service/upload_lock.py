"""The lock of a resumable upload, held while a part streams or a commit runs.

Short TTL, renewed by a task on the event loop every third of it: a killed API process
frees its uploads within ``upload_lock_ttl_s``, while a slow part or a long commit keeps
its lock as long as the process lives.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator

import redis
from fastapi import HTTPException, status

from service.datasets_store import UploadStore

log = logging.getLogger(__name__)


@contextlib.asynccontextmanager
async def upload_lock(uploads: UploadStore, upload_id: str, ttl_s: float) -> AsyncIterator[str]:
    token = uploads.try_lock(upload_id, ttl_s)
    if token is None:
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            "this upload is busy (a part arriving or a commit running); retry",
        )

    async def renew() -> None:
        while True:
            await asyncio.sleep(ttl_s / 3.0)
            try:
                if not uploads.renew(upload_id, token, ttl_s):
                    log.warning("upload %s: lock lost", upload_id)
                    return
            except redis.RedisError:  # Redis restarting: the TTL has slack, try again
                log.warning("upload %s: could not renew the lock", upload_id)

    renewer = asyncio.create_task(renew())
    try:
        yield token
    finally:
        renewer.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await renewer
        uploads.unlock(upload_id, token)
