"""Files of a registered dataset that clients read as they are: its ground truth.

The web page plots a job's error over time against the dataset's ground truth
(``ground_truth.tum``, written by ``slam synth`` and ``slam convert``); the job's own
trajectories are artefacts already.
"""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, status
from fastapi.responses import FileResponse

from service.deps import CurrentOwner, DatasetStoreDep, StorageDep
from service.models import Message
from service.routes.records import DatasetId, owned
from slam_core.io.dataset import GROUND_TRUTH_FILE

router = APIRouter(prefix="/v1/datasets", tags=["datasets"])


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
    owned(datasets, dataset_id, owner)
    path = storage.dataset_data(dataset_id) / GROUND_TRUTH_FILE
    if not path.is_file():
        raise HTTPException(
            status.HTTP_404_NOT_FOUND, f"dataset {dataset_id} has no {GROUND_TRUTH_FILE}"
        )
    return FileResponse(path, media_type="text/plain", filename=GROUND_TRUTH_FILE)
