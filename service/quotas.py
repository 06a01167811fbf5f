"""Per-key quotas (``SLAM_QUOTA_*``): open uploads, datasets and stored bytes; 429 beyond."""

from __future__ import annotations

from fastapi import HTTPException, status

from service.datasets_store import DatasetStore, UploadStore
from service.settings import Settings


def _refuse(message: str) -> HTTPException:
    return HTTPException(status.HTTP_429_TOO_MANY_REQUESTS, f"quota exceeded: {message}")


def check_new_upload(
    owner: str, size: int, settings: Settings, datasets: DatasetStore, uploads: UploadStore
) -> None:
    """Before a resumable upload starts: room for one more open upload of ``size`` bytes."""
    open_uploads = uploads.open_uploads(owner)
    if len(open_uploads) >= settings.quota_open_uploads:
        raise _refuse(
            f"{len(open_uploads)} unfinished uploads (limit {settings.quota_open_uploads}); "
            "commit or delete some first"
        )
    check_bytes(owner, size, settings, datasets, uploads, open_uploads=open_uploads)


def check_new_dataset(owner: str, settings: Settings, datasets: DatasetStore) -> None:
    count = datasets.count(owner)
    if count >= settings.quota_datasets:
        raise _refuse(f"{count} datasets (limit {settings.quota_datasets}); delete some first")


def check_bytes(
    owner: str,
    adding: int,
    settings: Settings,
    datasets: DatasetStore,
    uploads: UploadStore,
    open_uploads: list[dict[str, object]] | None = None,
) -> None:
    pending = open_uploads if open_uploads is not None else uploads.open_uploads(owner)
    used = datasets.stored_bytes(owner) + sum(int(str(u["size"])) for u in pending)
    if used + adding > settings.quota_stored_bytes:
        raise _refuse(
            f"{used} bytes stored or announced, {adding} more would pass the limit of "
            f"{settings.quota_stored_bytes} bytes"
        )
