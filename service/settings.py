"""Settings of the API and the workers: one pydantic-settings class, read from ``SLAM_*``.

Built by the cached :func:`get_settings` (never at import time), so tests can set the
environment first or pass their own ``Settings`` to ``create_app``.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Annotated

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

GIB = 1 << 30
MIB = 1 << 20


class Settings(BaseSettings):
    """Every knob of the service. Environment variable = ``SLAM_`` + field name, upper case."""

    model_config = SettingsConfigDict(env_prefix="SLAM_", extra="ignore")

    redis_url: str = Field(
        default="redis://127.0.0.1:6379/0", description="Broker and job records."
    )
    storage_root: Path = Field(
        default=Path("var/storage"), description="Datasets, checkpoints, artefacts."
    )
    api_keys: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="Accepted bearer keys, comma separated. Each key is its own tenant.",
    )

    # --- uploads and unpacking -----------------------------------------------------------
    max_upload_bytes: int = Field(default=10 * GIB, gt=0, description="Largest archive accepted.")
    max_part_bytes: int = Field(
        default=64 * MIB, gt=0, description="Largest part of a chunked upload."
    )
    max_unpacked_bytes: int = Field(
        default=50 * GIB, gt=0, description="Archive bomb cap: total size."
    )
    max_unpacked_files: int = Field(
        default=200_000, gt=0, description="Archive bomb cap: file count."
    )
    max_header_bytes: int = Field(
        default=16 * 1024, gt=0, description="Larger request heads get 431."
    )
    upload_ttl_s: int = Field(default=7 * 24 * 3600, gt=0, description="Unfinished uploads expire.")
    upload_lock_ttl_s: float = Field(
        default=20.0,
        gt=0,
        description=(
            "Lock of an upload while a part streams or a commit runs; renewed at 1/3, so a "
            "killed API frees it within this."
        ),
    )
    max_concurrent_ingests: int = Field(
        default=2,
        gt=0,
        description="Uploads unpacked and validated at once per API process; more get 429.",
    )
    ingest_memory_bytes: int = Field(
        default=3 * GIB,
        gt=0,
        description="Address-space limit of the child process that validates a dataset.",
    )

    # --- per-key quotas (429 beyond them) ------------------------------------------------
    quota_open_uploads: int = Field(default=20, gt=0, description="Unfinished uploads per key.")
    quota_datasets: int = Field(default=200, gt=0, description="Registered datasets per key.")
    quota_stored_bytes: int = Field(
        default=200 * GIB,
        gt=0,
        description="Bytes per key: unpacked datasets plus the declared size of open uploads.",
    )

    # --- jobs and workers ----------------------------------------------------------------
    chunk_scans: int = Field(default=2000, gt=0, description="Default scans per chunk task.")
    max_chunk_scans: int = Field(
        default=20_000, gt=0, description="Largest chunk a job may ask for."
    )
    visibility_timeout_s: int = Field(
        default=600,
        gt=0,
        description=(
            "Broker redelivers an unacked task after this: how long a job waits after its "
            "whole worker died. Keep it well above the time of one chunk."
        ),
    )
    restore_interval_s: int = Field(
        default=10, gt=0, description="How often a worker looks for expired unacked tasks."
    )
    restore_throttle: int = Field(
        default=3, gt=0, description="Only every n-th of those looks scans Redis."
    )
    lock_ttl_s: float = Field(
        default=15.0,
        gt=0,
        description=(
            "Per-job lock lifetime; heartbeat at 1/3. A job whose worker died is sent again "
            "within this plus the sweep interval."
        ),
    )
    sweep_interval_s: float = Field(
        default=5.0, gt=0, description="How often a worker looks for stalled or orphaned jobs."
    )
    stall_after_s: float = Field(
        default=900.0,
        gt=0,
        description=(
            "An active job unchanged and unlocked this long gets its next step sent again "
            "(a message lost between broker and worker). Above the visibility timeout."
        ),
    )
    queue_name: str = Field(default="slam", description="Celery queue of the chunk tasks.")
    liveness_file: Path | None = Field(
        default=None,
        description=(
            "A worker's main process touches this file while it is connected to the broker "
            "and removes it when it stops (worker/liveness.py); its age is the compose "
            "healthcheck. Unset: no file."
        ),
    )
    liveness_interval_s: float = Field(
        default=5.0, gt=0, description="How often the worker touches its liveness file."
    )
    texture_part_pairs: int = Field(
        default=25, gt=0, description="Stereo pairs per texture part (parts run in parallel)."
    )

    # --- job notifications -----------------------------------------------------------------
    webhook_allowed_hosts: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="Hosts a job's webhook_url may name, comma separated (none: no webhooks).",
    )
    webhook_max_attempts: int = Field(default=5, gt=0, le=20, description="Calls per webhook.")
    webhook_backoff_s: float = Field(
        default=2.0, gt=0, description="Wait before the first retry; doubles after each."
    )
    webhook_timeout_s: float = Field(default=10.0, gt=0, description="Timeout of one call.")

    @field_validator("api_keys", "webhook_allowed_hosts", mode="before")
    @classmethod
    def _split_keys(cls, value: object) -> object:
        if isinstance(value, str):
            return [k.strip() for k in value.split(",") if k.strip()]
        return value

    @property
    def lock_heartbeat_s(self) -> float:
        return self.lock_ttl_s / 3.0


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process-wide settings, read once from the environment."""
    return Settings()
