"""Files of a registered dataset that clients read as they are: its ground truth.

The web page plots a job's error over time against the dataset's ground truth
(``ground_truth.tum``, written by ``slam synth`` and ``slam convert``); the job's own
trajectories are artefacts already.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, status
from fastapi import Path as PathParam
from fastapi.responses import FileResponse

from service.deps import CurrentOwner, DatasetStoreDep, StorageDep
from service.models import ID_PATTERN, Message
from slam_core.io.dataset import GROUND_TRUTH_FILE

router = APIRouter(prefix="/v1/datasets", tags=["datasets"])

DatasetId = Annotated[str, PathParam(pattern=ID_PATTERN, description="A dataset id.")]


@router.get(
    "/{dataset_id}/ground_truth.tum",
    response_class=FileResponse,
    responses={
        200: {"content": {"text/plain": {}}, "description": "TUM: t x y z qx qy qz qw"},
        401: {"model": Message},
        404: {"model": Message},
    },
    summary="The dataset's ground-truth trajectory (TUM), when it has one",
)
def get_ground_truth(
    dataset_id: DatasetId, owner: CurrentOwner, datasets: DatasetStoreDep, storage: StorageDep
) -> FileResponse:
    record = datasets.get(dataset_id)
    if record is None or record["owner"] != owner:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no dataset {dataset_id}")
    path = storage.dataset_data(dataset_id) / GROUND_TRUTH_FILE
    if not path.is_file():
        raise HTTPException(
            status.HTTP_404_NOT_FOUND, f"dataset {dataset_id} has no {GROUND_TRUTH_FILE}"
        )
    return FileResponse(path, media_type="text/plain", filename=GROUND_TRUTH_FILE)
