"""What every resource route shares: the path ids, the page size, the owner check."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import HTTPException, Query, status
from fastapi import Path as PathParam

from service.models import ID_PATTERN
from service.records import RecordStore

DatasetId = Annotated[str, PathParam(pattern=ID_PATTERN, description="A dataset id.")]
UploadId = Annotated[str, PathParam(pattern=ID_PATTERN, description="An upload id.")]
JobId = Annotated[str, PathParam(pattern=ID_PATTERN, description="A job id.")]
# At most 1000 items a page: ``client.py`` asks for that many.
LimitQuery = Annotated[int, Query(ge=1, le=1000)]


def owned(store: RecordStore, record_id: str, owner: str) -> dict[str, Any]:
    """The record if ``owner`` has it, else 404 (another key's record does not exist)."""
    record = store.get(record_id)
    if record is None or record.get("owner") != owner:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no {store.kind} {record_id}")
    return record
