"""Request and response bodies of the HTTP API, named by role."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, ValidatorFunctionWrapHandler, WrapValidator

from service.jobs_store import JobState
from slam_core.config import RunParams

ID_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"


class FieldError(BaseModel):
    loc: str = Field(description="Dotted path of the field, e.g. `params.particles`.")
    msg: str
    type: str


class Message(BaseModel):
    """Every error body: ``detail`` says what is wrong; validation errors list the fields."""

    detail: str
    errors: list[FieldError] | None = None


def error_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """The OpenAPI ``responses`` of these error statuses, each answered with a ``Message``."""
    return {code: {"model": Message} for code in codes}


def _strict_params(value: Any, handler: ValidatorFunctionWrapHandler) -> Any:
    # The API takes no "30" for an int and no true for a number (the CLI may stay lax):
    # strictness has to be asked for at validation time to reach nested models.
    if isinstance(value, dict):
        return RunParams.model_validate(value, strict=True)
    return handler(value)


StrictRunParams = Annotated[RunParams, WrapValidator(_strict_params)]


class Health(BaseModel):
    status: str
    version: str = Field(description="The service's version (as `slam --version`).")
    checks: dict[str, str] = Field(default_factory=dict)


# --- datasets ----------------------------------------------------------------------------
class Extent(BaseModel):
    x: list[float] = Field(description="[min, max] of the dead-reckoned x (m).")
    y: list[float] = Field(description="[min, max] of the dead-reckoned y (m).")


class ProfilePublic(BaseModel):
    name: str = Field(description="'car' or 'indoor'.")
    reasons: list[str]
    facts: dict[str, float | int | None] = Field(
        description="Measured on the log: scan rate, beams, beam elevation, ranges, speed, "
        "the heading drift standing still (None: the log never stood still long enough)."
    )
    applied: dict[str, Any] = Field(description="What the profile sets over the defaults.")


class DatasetFacts(BaseModel):
    scans: int
    beams: int
    lidar_rate_hz: float
    duration_s: float
    images: int = Field(description="Stereo pairs.")
    has_ground_truth: bool
    path_length_m: float
    extent: Extent
    warnings: list[str] = Field(default_factory=list)
    profile: ProfilePublic | None = Field(
        None, description="The run profile 'auto' picks for this log, and why."
    )


class DatasetPublic(BaseModel):
    id: str
    name: str
    sha256: str
    size_bytes: int
    format: str
    created_at: datetime
    facts: DatasetFacts


class DatasetList(BaseModel):
    data: list[DatasetPublic]
    count: int = Field(description="All matching, not only this page.")


class UploadCreate(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={"examples": [{"name": "drive-2026-12-15", "size": 52428800}]},
    )

    name: str = Field("dataset", min_length=1, max_length=200)
    size: int = Field(gt=0, description="Total bytes of the archive.")
    sha256: str | None = Field(
        None, pattern=r"^[0-9a-f]{64}$", description="Checked at commit when given."
    )


class UploadPublic(BaseModel):
    id: str
    name: str
    size: int
    offset: int = Field(description="Bytes received so far: send the next part from here.")
    sha256: str | None
    max_part_bytes: int
    created_at: datetime


# --- jobs --------------------------------------------------------------------------------
class JobCreate(BaseModel):
    # The example is what "Try it out" in /docs sends: valid parameters (a generated one
    # would set z_min = z_max = 0, which is refused); the dataset id is one to replace.
    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={
            "examples": [
                {
                    "dataset_id": "ds_0123456789abcdef",
                    "params": {"particles": 100, "resolution": 0.2, "frame_every": 500},
                }
            ]
        },
    )

    dataset_id: str = Field(pattern=ID_PATTERN)
    params: StrictRunParams = Field(default_factory=RunParams)
    chunk_scans: int | None = Field(
        None, ge=1, description="Scans per chunk task (server default when omitted)."
    )
    webhook_url: str | None = Field(
        None,
        max_length=2000,
        description="Called (POST, the job record, signed) when the job ends; its host must "
        "be in the server's SLAM_WEBHOOK_ALLOWED_HOSTS.",
    )


class WebhookStatus(BaseModel):
    url: str
    state: str = Field(description="pending, delivered or failed (after the last attempt).")
    attempts: int
    last_status: int | None = None
    last_error: str | None = None


class JobPublic(BaseModel):
    id: str
    dataset_id: str
    state: JobState
    stage: str | None
    stages: list[str]
    progress: float = Field(description="Percent of the whole job.")
    scans_done: int
    scans_total: int | None
    chunks_done: int
    chunks_total: int | None
    parts_done: int = 0  # parts of the fanned-out stage running now (texture)
    parts_total: int = 0
    cancel_requested: bool
    created_at: datetime
    started_at: datetime | None
    updated_at: datetime
    finished_at: datetime | None
    eta_s: float | None = Field(description="Estimated seconds left.")
    error: str | None
    params: dict[str, Any] = Field(description="Every run parameter, after the defaults.")
    webhook: WebhookStatus | None = None


class JobList(BaseModel):
    data: list[JobPublic]
    count: int = Field(description="All matching, not only this page.")


class ArtifactPublic(BaseModel):
    name: str
    size: int
    media_type: str
    sha256: str


class ArtifactList(BaseModel):
    data: list[ArtifactPublic]
    count: int


class JobLogEntry(BaseModel):
    model_config = ConfigDict(extra="allow")

    step: int
    stage: str
    worker: str
    seconds: float
    at: datetime


class JobLog(BaseModel):
    data: list[JobLogEntry]
    count: int = Field(description="All entries, not only this page.")
