"""FastAPI dependencies, defined once as ``Annotated`` aliases."""

from __future__ import annotations

import hashlib
import hmac
from typing import Annotated

import redis
from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.datasets_store import DatasetStore, UploadStore
from service.ingest import Ingester
from service.jobs_store import JobStore
from service.queue import TaskQueue
from service.settings import Settings, get_settings
from service.storage import Storage

SettingsDep = Annotated[Settings, Depends(get_settings)]

_bearer = HTTPBearer(auto_error=False, description="An API key from the server's settings.")


def owner_of(key: str) -> str:
    """The tenant id of a key: a digest, so keys themselves never reach Redis."""
    return hashlib.sha256(key.encode()).hexdigest()[:24]


def current_owner(
    settings: SettingsDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> str:
    challenge = {"WWW-Authenticate": "Bearer"}
    if credentials is None:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "missing API key: send the header 'Authorization: Bearer <key>'",
            headers=challenge,
        )
    given = credentials.credentials.encode("utf-8", "surrogateescape")
    for key in settings.api_keys:
        if hmac.compare_digest(given, key.encode()):
            return owner_of(key)
    raise HTTPException(status.HTTP_401_UNAUTHORIZED, "invalid API key", headers=challenge)


CurrentOwner = Annotated[str, Depends(current_owner)]


def get_redis(request: Request) -> redis.Redis:
    client: redis.Redis = request.app.state.redis
    return client


RedisDep = Annotated[redis.Redis, Depends(get_redis)]


def get_storage(settings: SettingsDep) -> Storage:
    return Storage(settings.storage_root)


StorageDep = Annotated[Storage, Depends(get_storage)]


def get_job_store(client: RedisDep) -> JobStore:
    return JobStore(client)


JobStoreDep = Annotated[JobStore, Depends(get_job_store)]


def get_dataset_store(client: RedisDep) -> DatasetStore:
    return DatasetStore(client)


DatasetStoreDep = Annotated[DatasetStore, Depends(get_dataset_store)]


def get_upload_store(client: RedisDep, settings: SettingsDep) -> UploadStore:
    return UploadStore(client, settings.upload_ttl_s)


UploadStoreDep = Annotated[UploadStore, Depends(get_upload_store)]


def get_queue(request: Request) -> TaskQueue:
    queue: TaskQueue = request.app.state.queue
    return queue


QueueDep = Annotated[TaskQueue, Depends(get_queue)]


async def get_ingester(request: Request, settings: SettingsDep) -> Ingester:
    """One per app, made on first use (async: runs on the event loop, so no race)."""
    state = request.app.state
    if getattr(state, "ingester", None) is None:
        state.ingester = Ingester(settings)
    ingester: Ingester = state.ingester
    return ingester


IngesterDep = Annotated[Ingester, Depends(get_ingester)]
