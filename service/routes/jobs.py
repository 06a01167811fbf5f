"""Jobs: create (enqueue), list, status, cancel, delete, artefacts and the live preview."""

from __future__ import annotations

from typing import Annotated, Any

import structlog
from fastapi import APIRouter, HTTPException, Query, Response, status
from fastapi import Path as PathParam
from fastapi.responses import FileResponse, StreamingResponse

from service import webhooks
from service.deps import (
    CurrentOwner,
    DatasetStoreDep,
    JobStoreDep,
    QueueDep,
    SettingsDep,
    StorageDep,
)
from service.jobs_store import ACTIVE_STATES, TERMINAL_STATES, JobState, now_iso
from service.models import (
    ArtifactList,
    ArtifactPublic,
    JobCreate,
    JobList,
    JobLog,
    JobLogEntry,
    JobPublic,
    Message,
    error_responses,
)
from service.params import effective_params, stage_weights
from service.routes.records import JobId, LimitQuery, owned
from service.storage import is_safe_name
from service.zipstream import zip_stream
from slam_core.config import RunParams

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])

_ERRORS = error_responses(400, 401, 404, 409)


def _public(job: dict[str, Any]) -> JobPublic:
    return JobPublic.model_validate(job)


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=JobPublic,
    responses={**_ERRORS, 422: {"description": "Invalid parameters (field and reason)"}},
    summary="Start a SLAM job on a dataset",
)
def create_job(
    body: JobCreate,
    owner: CurrentOwner,
    settings: SettingsDep,
    jobs: JobStoreDep,
    datasets: DatasetStoreDep,
    queue: QueueDep,
) -> JobPublic:
    dataset = owned(datasets, body.dataset_id, owner)
    chunk_scans = body.chunk_scans or settings.chunk_scans
    if chunk_scans > settings.max_chunk_scans:
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            f"chunk_scans: must be at most {settings.max_chunk_scans}, got {chunk_scans}",
        )
    webhook = None
    if body.webhook_url is not None:
        problem = webhooks.refusal(body.webhook_url, settings)
        if problem is not None:
            raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, problem)
        webhook = {"url": body.webhook_url, "state": "pending", "attempts": 0}
    facts = dataset.get("facts", {})
    params = effective_params(body.params, facts)
    job = jobs.create(
        owner=owner,
        dataset_id=body.dataset_id,
        params=params,
        chunk_scans=chunk_scans,
        stage_weights=stage_weights(RunParams.model_validate(params), facts),
        profile=facts.get("profile"),
        webhook=webhook,
    )
    structlog.contextvars.bind_contextvars(job_id=job["id"])
    queue.send_step(job["stages"][0], job["id"], 0)
    return _public(job)


@router.get("", response_model=JobList, responses=_ERRORS, summary="Jobs of this key")
def list_jobs(
    owner: CurrentOwner,
    jobs: JobStoreDep,
    state: Annotated[JobState | None, Query(description="Only jobs in this state.")] = None,
    skip: Annotated[int, Query(ge=0, description="Leave out the newest `skip` jobs.")] = 0,
    limit: LimitQuery = 100,
) -> JobList:
    matching = jobs.for_owner(owner, state.value if state else None)
    data = [_public(j) for j in matching[skip : skip + limit]]
    return JobList(data=data, count=len(matching))


@router.get("/{job_id}", response_model=JobPublic, responses=_ERRORS, summary="A job's status")
def get_job(job_id: JobId, owner: CurrentOwner, jobs: JobStoreDep) -> JobPublic:
    return _public(owned(jobs, job_id, owner))


@router.post(
    "/{job_id}/cancel",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=JobPublic,
    responses=_ERRORS,
    summary="Cancel a job (a running one stops after its current chunk)",
)
def cancel_job(
    job_id: JobId, owner: CurrentOwner, settings: SettingsDep, jobs: JobStoreDep, queue: QueueDep
) -> JobPublic:
    job = owned(jobs, job_id, owner)
    if job["state"] in TERMINAL_STATES:
        raise HTTPException(status.HTTP_409_CONFLICT, f"job {job_id} already {job['state']}")
    jobs.update(job_id, cancel_requested=True)
    # A job no chunk has started yet is canceled at once; the lock keeps a worker out
    # while we look. A running job is canceled by its worker at the end of the chunk.
    token = jobs.acquire_lock(job_id, settings.lock_ttl_s)
    if token is not None:
        try:
            current = jobs.get(job_id)
            if current is not None and current["state"] == JobState.queued:
                stamp = now_iso()
                jobs.update(job_id, state=JobState.canceled.value, finished_at=stamp, eta_s=None)
                if current.get("webhook"):
                    queue.send_webhook(job_id)
        finally:
            jobs.release_lock(job_id, token)
    return _public(owned(jobs, job_id, owner))


@router.delete(
    "/{job_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    responses=_ERRORS,
    summary="Delete a finished job and its files",
)
def delete_job(
    job_id: JobId, owner: CurrentOwner, jobs: JobStoreDep, storage: StorageDep
) -> Response:
    job = owned(jobs, job_id, owner)
    if job["state"] in ACTIVE_STATES:
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"job {job_id} is {job['state']}: cancel it first, then delete it",
        )
    jobs.delete(job)
    storage.remove(storage.job_dir(job_id))
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get(
    "/{job_id}/artifacts",
    response_model=ArtifactList,
    responses=_ERRORS,
    summary="Artefacts of a job (empty until it has succeeded)",
)
def list_artifacts(job_id: JobId, owner: CurrentOwner, jobs: JobStoreDep) -> ArtifactList:
    job = owned(jobs, job_id, owner)
    data = [ArtifactPublic.model_validate(a) for a in job.get("artifacts") or []]
    return ArtifactList(data=data, count=len(data))


@router.get(
    "/{job_id}/artifacts.zip",
    responses={
        **_ERRORS,
        200: {"content": {"application/zip": {}}, "description": "Every artefact in one zip"},
    },
    response_class=StreamingResponse,
    summary="Download every artefact of a job as one zip (stored, streamed as it is built)",
)
def get_artifacts_zip(
    job_id: JobId, owner: CurrentOwner, jobs: JobStoreDep, storage: StorageDep
) -> StreamingResponse:
    job = owned(jobs, job_id, owner)
    names = [a["name"] for a in job.get("artifacts") or []]
    paths = [storage.artifact_path(job_id, n) for n in names]
    if not names or not all(p.is_file() for p in paths):
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"job {job_id} has no artifacts yet")
    return StreamingResponse(
        zip_stream(paths),
        media_type="application/zip",
        headers={"Content-Disposition": f'attachment; filename="{job_id}.zip"'},
    )


@router.get(
    "/{job_id}/log",
    response_model=JobLog,
    responses=_ERRORS,
    summary="The job's log: one entry per committed step (stage, worker, seconds), paged",
)
def get_job_log(
    job_id: JobId,
    owner: CurrentOwner,
    jobs: JobStoreDep,
    skip: Annotated[int, Query(ge=0, description="Leave out the first `skip` entries.")] = 0,
    limit: LimitQuery = 100,
) -> JobLog:
    owned(jobs, job_id, owner)
    entries = jobs.chunk_log(job_id, skip, skip + limit - 1)
    data = [JobLogEntry.model_validate(e) for e in entries]
    return JobLog(data=data, count=jobs.chunk_log_length(job_id))


@router.head(
    "/{job_id}/artifacts/{name}",
    responses={**_ERRORS, 200: {"description": "Size and type of the artefact, no body"}},
    response_class=FileResponse,
    summary="An artefact's size and type without its body",
)
@router.get(
    "/{job_id}/artifacts/{name}",
    responses={
        **_ERRORS,
        200: {"content": {"application/octet-stream": {}}, "description": "The file"},
        206: {"description": "Part of the file (Range request)"},
        416: {"model": Message},
    },
    response_class=FileResponse,
    summary="Download an artefact; Range requests resume a broken download",
)
def get_artifact(
    job_id: JobId,
    name: Annotated[
        str,
        PathParam(
            max_length=128,
            pattern=r"^[A-Za-z0-9](?:\.?[A-Za-z0-9_-])*\.?$",  # no ".."
            description="An artefact name (as listed by .../artifacts).",
        ),
    ],
    owner: CurrentOwner,
    jobs: JobStoreDep,
    storage: StorageDep,
) -> FileResponse:
    if not is_safe_name(name):
        raise HTTPException(
            status.HTTP_400_BAD_REQUEST,
            f"invalid artifact name {name!r}: a plain file name, without '/', '\\' or '..'",
        )
    job = owned(jobs, job_id, owner)
    entry = next((a for a in job.get("artifacts") or [] if a["name"] == name), None)
    path = storage.artifact_path(job_id, name)
    if entry is None or not path.is_file():
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"job {job_id} has no artifact {name!r}")
    return FileResponse(path, media_type=entry["media_type"], filename=name)


@router.get(
    "/{job_id}/preview",
    responses={**_ERRORS, 200: {"content": {"image/png": {}}, "description": "Map so far"}},
    response_class=FileResponse,
    summary="The occupancy map so far, as PNG, refreshed after every chunk",
)
def get_preview(
    job_id: JobId, owner: CurrentOwner, jobs: JobStoreDep, storage: StorageDep
) -> FileResponse:
    owned(jobs, job_id, owner)
    path = storage.preview_path(job_id)
    if not path.is_file():
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"job {job_id} has no preview yet")
    return FileResponse(path, media_type="image/png", headers={"Cache-Control": "no-store"})
