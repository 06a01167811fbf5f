"""The stages of a job, one bounded step at a time; each calls ``slam_core`` and stores.

``slam``: one chunk of scans per step, from the last checkpoint to the next, then the
engine state is saved (``save_state`` writes a temp file and renames it) and a preview of
the map is written. ``render``: the artefacts from the final state. A ``texture`` stage
would sit between them, also chunked over the images, resuming from its own checkpoint.
"""

from __future__ import annotations

import hashlib
import json
import mimetypes
import os
import shutil
import zipfile
from collections import OrderedDict
from pathlib import Path
from typing import Any

import cv2

from service.storage import sha256_file
from slam_core.artifacts import map_image
from slam_core.config import RunParams
from slam_core.engine import SlamEngine, SlamInputs
from slam_core.io.dataset import Dataset, open_dataset
from slam_core.pipeline import prepare_inputs, write_artifacts
from worker.runner import StepResult, WorkerContext, chunks_for

# Reading a real drive takes seconds; a worker keeps the last few it used.
_INPUTS: OrderedDict[str, tuple[Dataset, SlamInputs]] = OrderedDict()
_INPUTS_KEEP = 2

MEDIA_TYPES = {
    ".png": "image/png",
    ".npy": "application/x-npy",
    ".json": "application/json",
    ".tum": "text/plain",
    ".csv": "text/csv",
    ".zip": "application/zip",
    ".mp4": "video/mp4",
    ".avi": "video/x-msvideo",
}


def _inputs(ctx: WorkerContext, dataset_id: str, params: RunParams) -> tuple[Dataset, SlamInputs]:
    key = hashlib.sha256(f"{dataset_id}\n{params.model_dump_json()}".encode()).hexdigest()
    if key in _INPUTS:
        _INPUTS.move_to_end(key)
        return _INPUTS[key]
    dataset = open_dataset(ctx.storage.dataset_data(dataset_id))
    value = (dataset, prepare_inputs(dataset, params))
    _INPUTS[key] = value
    while len(_INPUTS) > _INPUTS_KEEP:
        _INPUTS.popitem(last=False)
    return value


def _engine(ctx: WorkerContext, job: dict[str, Any]) -> tuple[Dataset, RunParams, SlamEngine]:
    params = RunParams.model_validate(job["params"])
    dataset, inputs = _inputs(ctx, job["dataset_id"], params)
    checkpoint = ctx.storage.latest_checkpoint(job["id"])
    if checkpoint is None:
        return dataset, params, SlamEngine(inputs, params)
    return dataset, params, SlamEngine.restore(inputs, params, checkpoint)


def _write_preview(ctx: WorkerContext, job_id: str, engine: SlamEngine) -> None:
    trajectory, grid, _ = engine.result()
    if grid.n_tiles == 0:
        return
    rgb = map_image(grid.to_dense(), {"path": trajectory.xy})
    ok, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if ok:
        ctx.storage.write_bytes_atomic(ctx.storage.preview_path(job_id), png.tobytes())


def slam_chunk(ctx: WorkerContext, job: dict[str, Any]) -> StepResult:
    """Run scans up to the next chunk boundary and checkpoint the engine."""
    _, _, engine = _engine(ctx, job)
    chunk_scans = int(job["chunk_scans"])
    n = engine.n_scans
    # Chunk c ends at scan (c + 1) * chunk_scans: a rerun after a kill ends where the first
    # attempt would have, from the same state. A checkpoint already there (the worker died
    # after saving, before committing) is taken as it is.
    chunk = int(job["steps_done"]) - int(job.get("stage_step0", 0))
    target = min(n, (chunk + 1) * chunk_scans)
    if engine.scans_done < target or ctx.storage.latest_checkpoint(job["id"]) is None:
        engine.run(max_scans=max(0, target - engine.scans_done))
        folder = ctx.storage.checkpoint_dir(job["id"])
        folder.mkdir(parents=True, exist_ok=True)
        saved = engine.save_state(ctx.storage.checkpoint_path(job["id"], engine.scans_done))
        for old in folder.glob("state-*.npz"):
            if old != saved:
                old.unlink(missing_ok=True)
        _write_preview(ctx, job["id"], engine)
    return StepResult(
        stage_done=engine.done,
        stage_fraction=engine.scans_done / n if n else 1.0,
        fields={
            "scans_done": engine.scans_done,
            "scans_total": n,
            "chunks_done": chunks_for(engine.scans_done, chunk_scans) if engine.scans_done else 0,
            "chunks_total": chunks_for(n, chunk_scans),
        },
    )


def _zip_folder(folder: Path, target: Path) -> Path:
    """A reproducible zip (fixed stamps, sorted names) of ``folder``."""
    with zipfile.ZipFile(target, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for path in sorted(p for p in folder.rglob("*") if p.is_file()):
            info = zipfile.ZipInfo(str(path.relative_to(folder)), date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, path.read_bytes())
    return target


def manifest_of(folder: Path) -> list[dict[str, Any]]:
    entries = []
    for path in sorted(p for p in folder.iterdir() if p.is_file()):
        media = MEDIA_TYPES.get(path.suffix.lower()) or (
            mimetypes.guess_type(path.name)[0] or "application/octet-stream"
        )
        entries.append(
            {
                "name": path.name,
                "size": path.stat().st_size,
                "media_type": media,
                "sha256": sha256_file(path),
            }
        )
    return entries


def render(ctx: WorkerContext, job: dict[str, Any]) -> StepResult:
    """Write the artefacts from the final engine state; folders (frames) become zips."""
    dataset, params, engine = _engine(ctx, job)
    staging = ctx.storage.temp_path(f"artifacts-{job['id']}")
    staging.mkdir(parents=True)
    try:
        write_artifacts(
            engine.result(), dataset, params, staging, {"engine": float(job["compute_s"])}
        )
        for sub in sorted(p for p in staging.iterdir() if p.is_dir()):
            _zip_folder(sub, staging / f"{sub.name}.zip")
            shutil.rmtree(sub)
        manifest = manifest_of(staging)
        (staging / ".manifest.json").write_text(json.dumps(manifest, indent=2))
        final = ctx.storage.artifacts_dir(job["id"])
        if final.exists():
            shutil.rmtree(final)
        final.parent.mkdir(parents=True, exist_ok=True)
        os.replace(staging, final)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return StepResult(stage_done=True, fields={"artifacts": manifest})
