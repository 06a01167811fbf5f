"""The stages of a job, one bounded step at a time; each calls ``slam_core`` and stores.

``slam``: one chunk of scans per step, from the last checkpoint to the next, writing a
frame at every multiple of ``frame_every`` scans; then the engine state is saved
(``save_state`` writes a temp file and renames it) and a preview of the map is written.
``texture``: a chunk of stereo pairs per step along the final trajectory, resuming from its
own checkpoint. ``render``: the artefacts from the final states (``products.finish_run``,
the same function ``slam run`` uses), the frames zipped.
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
import numpy as np

from service.storage import sha256_file
from slam_core.backend import final_result
from slam_core.config import RunParams
from slam_core.engine import SlamEngine, SlamInputs
from slam_core.frames import render_frame
from slam_core.io.dataset import Dataset, open_dataset
from slam_core.pipeline import prepare_inputs
from slam_core.products import finish_run, new_texture_builder, run_with_frames
from slam_core.profiles import resolve as resolve_profile
from slam_core.texture_stage import TextureBuilder
from worker.runner import StepResult, WorkerContext, chunks_for

# Stereo pairs per texture step: a pair takes well under a second, so a step is short.
TEXTURE_CHUNK_PAIRS = 25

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
    given = RunParams.model_validate(job["params"])
    dataset, inputs = _inputs(ctx, job["dataset_id"], given)
    params, _ = resolve_profile(given, inputs)  # the same every step: a function of the data
    checkpoint = ctx.storage.latest_checkpoint(job["id"])
    if checkpoint is None:
        return dataset, params, SlamEngine(inputs, params)
    return dataset, params, SlamEngine.restore(inputs, params, checkpoint)


def _write_preview(ctx: WorkerContext, job_id: str, engine: SlamEngine) -> None:
    if engine.grid.n_tiles == 0:
        return
    # Rendered from the tiles at a bounded size: cheap even when the map is large.
    rgb = render_frame(engine.grid, engine.poses[: engine.scans_done, :2], engine.particles)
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
        params = engine.params
        frames = ctx.storage.frames_dir(job["id"]) if params.frame_every > 0 else None
        run_with_frames(
            engine,
            max(0, target - engine.scans_done),
            frames,
            params.frame_every,
            params.frame_max_side,
        )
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


def _texture_builder(
    ctx: WorkerContext,
    job: dict[str, Any],
    dataset: Dataset,
    params: RunParams,
    engine: SlamEngine,
) -> TextureBuilder | None:
    """The job's texture builder along the final trajectory, at its last checkpoint."""
    if not params.texture.enabled or not dataset.images:
        return None  # no texture: the back end (loop_closure) need not run for it
    builder = new_texture_builder(dataset, final_result(engine, params)[0], params.texture)
    checkpoint = ctx.storage.texture_checkpoint(job["id"])
    if builder is not None and checkpoint is not None:
        with np.load(checkpoint) as state:
            builder.load_state_dict(dict(state))
    return builder


def texture_chunk(ctx: WorkerContext, job: dict[str, Any]) -> StepResult:
    """Place the next chunk of stereo pairs into the texture map and checkpoint it."""
    dataset, params, engine = _engine(ctx, job)
    builder = _texture_builder(ctx, job, dataset, params, engine)
    if builder is None or builder.total == 0:
        return StepResult(stage_done=True)
    chunk = int(job["steps_done"]) - int(job.get("stage_step0", 0))
    target = min(builder.total, (chunk + 1) * TEXTURE_CHUNK_PAIRS)
    if builder.done < target:
        builder.run(target - builder.done)
        path = ctx.storage.texture_checkpoint_path(job["id"], builder.done)
        with ctx.storage.atomic_file(path) as tmp, tmp.open("wb") as fh:
            np.savez(fh, **builder.state_dict())  # type: ignore[arg-type]  # numpy stub: kwds
        for old in ctx.storage.checkpoint_dir(job["id"]).glob("texture-*.npz"):
            if old != path:
                old.unlink(missing_ok=True)
    return StepResult(
        stage_done=builder.done >= builder.total, stage_fraction=builder.done / builder.total
    )


def render(ctx: WorkerContext, job: dict[str, Any]) -> StepResult:
    """Write the artefacts from the final states; the frames become frames.zip."""
    dataset, params, engine = _engine(ctx, job)
    builder = _texture_builder(ctx, job, dataset, params, engine)
    frames = ctx.storage.frames_dir(job["id"])
    staging = ctx.storage.temp_path(f"artifacts-{job['id']}")
    staging.mkdir(parents=True)
    result = final_result(engine, params)
    result[2]["profile"] = resolve_profile(RunParams.model_validate(job["params"]), engine.inputs)[
        1
    ].to_json()
    try:
        finish_run(
            staging,
            result,
            dataset,
            params,
            {"engine": float(job["compute_s"])},
            engine.inputs.odometry,
            frames if frames.is_dir() else None,
            builder,
        )
        if frames.is_dir():
            _zip_folder(frames, staging / "frames.zip")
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
