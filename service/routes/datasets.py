"""Datasets: streamed and resumable (chunked) uploads, listing, facts, deletion."""

from __future__ import annotations

import contextlib
import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Query, Request, Response, status
from starlette.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect

from service import quotas
from service.datasets_store import DatasetStore, UploadStore
from service.deps import (
    CurrentOwner,
    DatasetStoreDep,
    IngesterDep,
    JobStoreDep,
    SettingsDep,
    StorageDep,
    UploadStoreDep,
)
from service.ingest import Ingester, ingest_upload
from service.jobs_store import ACTIVE_STATES
from service.models import (
    DatasetList,
    DatasetPublic,
    Message,
    UploadCreate,
    UploadPublic,
    error_responses,
)
from service.routes.records import DatasetId, LimitQuery, UploadId, owned
from service.settings import Settings
from service.storage import Storage, sha256_file
from service.upload_lock import upload_lock

router = APIRouter(prefix="/v1/datasets", tags=["datasets"])

NameQuery = Annotated[str, Query(min_length=1, max_length=200, description="A label.")]

_ARCHIVE_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "description": "The archive bytes (zip or tar.gz), streamed.",
        "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}},
    }
}
_ERRORS: dict[int | str, dict[str, Any]] = {
    **error_responses(400, 401, 404, 409, 413, 422),
    429: {"model": Message, "description": "Quota or ingest capacity reached"},
    507: {"model": Message, "description": "The server's storage is full"},
}


@dataclass(frozen=True)
class UploadContext:
    """What the upload endpoints work with: the caller, the settings and the stores."""

    owner: str
    settings: Settings
    storage: Storage
    uploads: UploadStore
    datasets: DatasetStore
    ingester: Ingester


def _upload_context(
    owner: CurrentOwner,
    settings: SettingsDep,
    storage: StorageDep,
    uploads: UploadStoreDep,
    datasets: DatasetStoreDep,
    ingester: IngesterDep,
) -> UploadContext:
    return UploadContext(owner, settings, storage, uploads, datasets, ingester)


UploadContextDep = Annotated[UploadContext, Depends(_upload_context)]


def _declared_length(request: Request) -> int | None:
    raw = request.headers.get("content-length")
    if raw is None:
        return None
    try:
        value = int(raw)
    except ValueError:
        raise HTTPException(status.HTTP_400_BAD_REQUEST, "Content-Length is not a number") from None
    if value < 0:
        raise HTTPException(status.HTTP_400_BAD_REQUEST, "Content-Length is negative")
    return value


async def _receive_to(request: Request, path: Path, *, limit: int, append: bool) -> tuple[int, str]:
    """Stream the body into ``path``; return (bytes written, sha256 of those bytes).

    Memory stays at one network chunk whatever the size; past ``limit`` bytes the request is
    refused with 413. A broken connection leaves what arrived (the resume point).
    """
    digest = hashlib.sha256()
    written = 0
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("ab" if append else "xb") as out:
        try:
            async for chunk in request.stream():
                if not chunk:
                    continue
                written += len(chunk)
                if written > limit:
                    raise HTTPException(
                        status.HTTP_413_REQUEST_ENTITY_TOO_LARGE,
                        f"body exceeds the limit of {limit} bytes",
                    )
                digest.update(chunk)
                out.write(chunk)
        finally:
            out.flush()
    return written, digest.hexdigest()


def _public_dataset(record: dict[str, Any]) -> DatasetPublic:
    return DatasetPublic.model_validate(record)


async def _ingest(
    ctx: UploadContext, archive: Path, *, name: str, sha256: str, size: int
) -> DatasetPublic:
    record = await run_in_threadpool(
        ingest_upload,
        upload=archive,
        owner=ctx.owner,
        name=name,
        sha256=sha256,
        size=size,
        settings=ctx.settings,
        storage=ctx.storage,
        datasets=ctx.datasets,
        validator=ctx.ingester.validator,
    )
    return _public_dataset(record)


def _busy(settings: Settings) -> HTTPException:
    return HTTPException(
        status.HTTP_429_TOO_MANY_REQUESTS,
        f"{settings.max_concurrent_ingests} uploads are being unpacked and validated; retry",
        headers={"Retry-After": "10"},
    )


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=DatasetPublic,
    responses=_ERRORS,
    openapi_extra=_ARCHIVE_BODY,
    summary="Upload a dataset archive in one streamed request",
)
async def upload_dataset(
    request: Request, ctx: UploadContextDep, name: NameQuery = "dataset"
) -> DatasetPublic:
    owner, settings, storage = ctx.owner, ctx.settings, ctx.storage
    datasets, uploads = ctx.datasets, ctx.uploads
    declared = _declared_length(request)
    if declared is not None and declared > settings.max_upload_bytes:
        raise HTTPException(
            status.HTTP_413_REQUEST_ENTITY_TOO_LARGE,
            f"archive of {declared} bytes exceeds the limit of {settings.max_upload_bytes} bytes",
        )
    quotas.check_new_dataset(owner, settings, datasets)
    quotas.check_bytes(owner, declared or 0, settings, datasets, uploads)
    archive = storage.temp_path("upload")
    try:
        size, sha256 = await _receive_to(
            request, archive, limit=settings.max_upload_bytes, append=False
        )
    except ClientDisconnect:
        archive.unlink(missing_ok=True)
        raise HTTPException(status.HTTP_400_BAD_REQUEST, "upload interrupted") from None
    except BaseException:
        archive.unlink(missing_ok=True)
        raise
    if size == 0:
        archive.unlink(missing_ok=True)
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT, "empty body: send the archive bytes"
        )
    with ctx.ingester.slots.take() as got:
        if not got:
            archive.unlink(missing_ok=True)
            raise _busy(settings)
        return await _ingest(ctx, archive, name=name, sha256=sha256, size=size)


# --- resumable uploads: init, parts at an offset, commit ----------------------------------
def _public_upload(record: dict[str, Any], offset: int, settings: Settings) -> UploadPublic:
    return UploadPublic.model_validate(
        {**record, "offset": offset, "max_part_bytes": settings.max_part_bytes}
    )


def _offset(storage: Storage, upload_id: str) -> int:
    path = storage.upload_path(upload_id)
    return path.stat().st_size if path.exists() else 0


@router.post(
    "/uploads",
    status_code=status.HTTP_201_CREATED,
    response_model=UploadPublic,
    responses=_ERRORS,
    summary="Start a resumable upload",
)
def create_upload(body: UploadCreate, ctx: UploadContextDep) -> UploadPublic:
    owner, settings, storage = ctx.owner, ctx.settings, ctx.storage
    if body.size > settings.max_upload_bytes:
        # A declared size, not a body: an invalid value (the schema states the maximum).
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            f"size: archive of {body.size} bytes exceeds the limit of "
            f"{settings.max_upload_bytes} bytes",
        )
    quotas.check_new_upload(owner, body.size, settings, ctx.datasets, ctx.uploads)
    # Parts of uploads abandoned longer than their record lives are of no use to anyone.
    storage.sweep("uploads", max_age_s=settings.upload_ttl_s)
    record = ctx.uploads.create(owner=owner, name=body.name, size=body.size, sha256=body.sha256)
    path = storage.upload_path(record["id"])
    path.parent.mkdir(parents=True, exist_ok=True)
    path.touch()
    return _public_upload(record, 0, settings)


@router.get(
    "/uploads/{upload_id}",
    response_model=UploadPublic,
    responses=_ERRORS,
    summary="Where a resumable upload stands (its offset)",
)
def get_upload(upload_id: UploadId, ctx: UploadContextDep) -> UploadPublic:
    record = owned(ctx.uploads, upload_id, ctx.owner)
    return _public_upload(record, _offset(ctx.storage, upload_id), ctx.settings)


@router.put(
    "/uploads/{upload_id}/parts",
    response_model=UploadPublic,
    responses=_ERRORS,
    openapi_extra=_ARCHIVE_BODY,
    summary="Append the next part of a resumable upload at `offset`",
)
async def upload_part(
    upload_id: UploadId,
    request: Request,
    ctx: UploadContextDep,
    offset: Annotated[int, Query(ge=0, description="Must equal the bytes received so far.")],
) -> UploadPublic:
    owner, settings, storage, uploads = ctx.owner, ctx.settings, ctx.storage, ctx.uploads
    record = owned(uploads, upload_id, owner)
    if record.get("dataset_id"):
        raise HTTPException(
            status.HTTP_409_CONFLICT, f"upload already committed as {record['dataset_id']}"
        )
    async with upload_lock(uploads, upload_id, settings.upload_lock_ttl_s):
        current = _offset(storage, upload_id)
        if offset != current:
            raise HTTPException(
                status.HTTP_409_CONFLICT,
                f"offset {offset} does not match the {current} bytes received; resume at {current}",
            )
        limit = min(settings.max_part_bytes, record["size"] - current)
        declared = _declared_length(request)
        if declared is not None and declared > limit:
            raise HTTPException(
                status.HTTP_413_REQUEST_ENTITY_TOO_LARGE,
                f"part of {declared} bytes exceeds what is allowed here ({limit} bytes: the part "
                f"limit or the rest of the declared size)",
            )
        if declared == 0:
            raise HTTPException(
                status.HTTP_422_UNPROCESSABLE_CONTENT, "empty part: send the next bytes"
            )
        # On a broken connection what arrived stays; the client asks the offset and resumes.
        written = 0
        with contextlib.suppress(ClientDisconnect):
            written, _ = await _receive_to(
                request, storage.upload_path(upload_id), limit=limit, append=True
            )
        if written == 0 and declared is None:
            raise HTTPException(
                status.HTTP_422_UNPROCESSABLE_CONTENT, "empty part: send the next bytes"
            )
        uploads.touch(upload_id, owner)
        return _public_upload(record, _offset(storage, upload_id), settings)


@router.post(
    "/uploads/{upload_id}/commit",
    status_code=status.HTTP_201_CREATED,
    response_model=DatasetPublic,
    responses=_ERRORS,
    summary="Finish a resumable upload: check, unpack, validate and register the dataset",
)
async def commit_upload(upload_id: UploadId, ctx: UploadContextDep) -> DatasetPublic:
    owner, settings, storage = ctx.owner, ctx.settings, ctx.storage
    uploads, datasets = ctx.uploads, ctx.datasets
    record = owned(uploads, upload_id, owner)
    # Held through unpacking and validation, so a retried commit waits rather than racing.
    async with upload_lock(uploads, upload_id, settings.upload_lock_ttl_s):
        if record.get("dataset_id"):
            # A retried commit (the answer to the first was lost): same dataset again.
            return _public_dataset(owned(datasets, record["dataset_id"], owner))
        path = storage.upload_path(upload_id)
        received = _offset(storage, upload_id)
        if received != record["size"]:
            raise HTTPException(
                status.HTTP_409_CONFLICT,
                f"upload incomplete: {received} of {record['size']} bytes received",
            )
        quotas.check_new_dataset(owner, settings, datasets)
        with ctx.ingester.slots.take() as got:
            if not got:
                raise _busy(settings)  # the upload stays: commit again later
            sha256 = await run_in_threadpool(sha256_file, path)
            if record["sha256"] is not None and sha256 != record["sha256"]:
                storage.remove(path)
                uploads.delete(upload_id, owner)
                raise HTTPException(
                    status.HTTP_422_UNPROCESSABLE_CONTENT,
                    f"checksum mismatch: received sha256 {sha256}, declared {record['sha256']}; "
                    "the upload was discarded, start again",
                )
            archive = storage.temp_path("upload")
            path.rename(archive)
            try:
                dataset = await _ingest(
                    ctx, archive, name=record["name"], sha256=sha256, size=received
                )
            except Exception:
                uploads.delete(upload_id, owner)  # refused or failed: the bytes are gone
                raise
        uploads.mark_committed(upload_id, owner, dataset.id)
        return dataset


@router.delete(
    "/uploads/{upload_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    responses=_ERRORS,
    summary="Abandon a resumable upload",
)
def delete_upload(
    upload_id: UploadId, owner: CurrentOwner, storage: StorageDep, uploads: UploadStoreDep
) -> Response:
    owned(uploads, upload_id, owner)
    storage.remove(storage.upload_path(upload_id))
    uploads.delete(upload_id, owner)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


# --- registered datasets ------------------------------------------------------------------
@router.get("", response_model=DatasetList, responses=_ERRORS, summary="Datasets of this key")
def list_datasets(
    owner: CurrentOwner,
    datasets: DatasetStoreDep,
    skip: Annotated[int, Query(ge=0, description="Leave out the newest `skip`.")] = 0,
    limit: LimitQuery = 100,
) -> DatasetList:
    records = datasets.for_owner(owner)
    data = [_public_dataset(r) for r in records[skip : skip + limit]]
    return DatasetList(data=data, count=len(records))


@router.get(
    "/{dataset_id}", response_model=DatasetPublic, responses=_ERRORS, summary="A dataset's facts"
)
def get_dataset(
    dataset_id: DatasetId, owner: CurrentOwner, datasets: DatasetStoreDep
) -> DatasetPublic:
    return _public_dataset(owned(datasets, dataset_id, owner))


@router.delete(
    "/{dataset_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    responses=_ERRORS,
    summary="Delete a dataset that no active job uses",
)
def delete_dataset(
    dataset_id: DatasetId,
    owner: CurrentOwner,
    storage: StorageDep,
    datasets: DatasetStoreDep,
    jobs: JobStoreDep,
) -> Response:
    record = owned(datasets, dataset_id, owner)
    active = [j["id"] for j in jobs.jobs_of_dataset(dataset_id) if j["state"] in ACTIVE_STATES]
    if active:
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"dataset is used by active job(s) {', '.join(active)}; cancel them first",
        )
    datasets.delete(record)
    storage.remove(storage.dataset_dir(dataset_id))
    return Response(status_code=status.HTTP_204_NO_CONTENT)
