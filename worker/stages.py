"""The stages of a job (the handlers ``service.stage_table`` names); each calls ``slam_core``.

``slam``: one chunk of scans per step, from the last checkpoint to the next, writing a
frame at every multiple of ``frame_every`` scans; then the engine state is saved
(``save_state`` writes a temp file and renames it) and a preview of the map is written.
The last chunk also computes the run's final result once (``backend.final_result``: the
filter's, or the pose-graph back end's) and stores it (``final.npz``): the later stages
read it and never rerun the back end.
``texture``: fanned out. ``texture_plan`` splits the pairs along the final trajectory into
parts of at most ``settings.texture_part_pairs``, as even as can be, and decides
rectification once; each ``texture_part`` writes its part's colour sums and counts to its
own checkpoint.
``render``: the parts merged in their order, then the artefacts (``products.finish_run``,
the same function ``slam run`` uses), the frames zipped.
"""

from __future__ import annotations

import hashlib
import json
import math
import mimetypes
import os
import shutil
import time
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
from slam_core.grid import TiledGrid
from slam_core.io.dataset import Dataset, open_dataset
from slam_core.pipeline import prepare_inputs
from slam_core.products import finish_run, new_texture_builder, run_with_frames
from slam_core.profiles import resolve as resolve_profile
from slam_core.result import RunResult
from slam_core.texture import RoadView
from slam_core.texture_stage import TextureBuilder
from slam_core.trajectory import Trajectory
from worker.context import StepResult, WorkerContext, chunks_for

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
    dataset, params, inputs = _job_inputs(ctx, job)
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
    """Run scans up to the next chunk boundary and checkpoint the engine; after the last
    chunk, store the final result."""
    _, params, engine = _engine(ctx, job)
    chunk_scans = int(job["chunk_scans"])
    n = engine.n_scans
    # Chunk c ends at scan (c + 1) * chunk_scans: a rerun after a kill ends where the first
    # attempt would have, from the same state. A checkpoint already there (the worker died
    # after saving, before committing) is taken as it is.
    chunk = int(job["steps_done"]) - int(job.get("stage_step0", 0))
    target = min(n, (chunk + 1) * chunk_scans)
    timings: dict[str, float] = {}
    if engine.scans_done < target or ctx.storage.latest_checkpoint(job["id"]) is None:
        frames = ctx.storage.frames_dir(job["id"]) if params.frame_every > 0 else None
        run_with_frames(
            engine,
            max(0, target - engine.scans_done),
            frames,
            params.frame_every,
            params.frame_max_side,
            timings=timings,
        )
        folder = ctx.storage.checkpoint_dir(job["id"])
        folder.mkdir(parents=True, exist_ok=True)
        saved = engine.save_state(ctx.storage.checkpoint_path(job["id"], engine.scans_done))
        for old in folder.glob("state-*.npz"):
            if old != saved:
                old.unlink(missing_ok=True)
        _write_preview(ctx, job["id"], engine)
    if engine.done and not _final_path(ctx, job).is_file():
        began = time.perf_counter()
        result = final_result(engine, params)
        result.stats["profile"] = _profile_report(job, engine.inputs)
        _save_final(ctx, job, result)
        timings["backend"] = time.perf_counter() - began
    return StepResult(
        stage_done=engine.done,
        stage_fraction=engine.scans_done / n if n else 1.0,
        fields={
            "scans_done": engine.scans_done,
            "scans_total": n,
            "chunks_done": chunks_for(engine.scans_done, chunk_scans) if engine.scans_done else 0,
            "chunks_total": chunks_for(n, chunk_scans),
        },
        timings=timings,
    )


def _final_path(ctx: WorkerContext, job: dict[str, Any]) -> Path:
    return ctx.storage.checkpoint_dir(job["id"]) / "final.npz"


def _save_final(ctx: WorkerContext, job: dict[str, Any], result: RunResult) -> None:
    """The final (trajectory, grid, stats) in the job's storage, written then renamed."""
    trajectory, grid, stats = result
    arrays = {
        **grid.state_dict(),
        "trajectory_t_ns": trajectory.t_ns,
        "trajectory_poses": trajectory.poses,
        "stats": np.array(json.dumps(stats)),
    }
    with ctx.storage.atomic_file(_final_path(ctx, job)) as tmp, tmp.open("wb") as fh:
        np.savez(fh, **arrays)  # type: ignore[arg-type]  # numpy stub: kwds


def _load_final(ctx: WorkerContext, job: dict[str, Any]) -> RunResult:
    with np.load(_final_path(ctx, job)) as state:
        arrays = dict(state)
    trajectory = Trajectory(arrays["trajectory_t_ns"], arrays["trajectory_poses"])
    return RunResult(
        trajectory, TiledGrid.from_state_dict(arrays), json.loads(str(arrays["stats"]))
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


def _job_inputs(ctx: WorkerContext, job: dict[str, Any]) -> tuple[Dataset, RunParams, SlamInputs]:
    """The dataset, the effective parameters and the engine's inputs of a job. The record
    holds the parameters after the profile; one without (a dataset older than profiles)
    gets it chosen from the data here, the same every step."""
    given = RunParams.model_validate(job["params"])
    dataset, inputs = _inputs(ctx, job["dataset_id"], given)
    params, _ = resolve_profile(given, inputs)
    return dataset, params, inputs


def _profile_report(job: dict[str, Any], inputs: SlamInputs) -> dict[str, Any]:
    """The profile choice for summary.json: the one made at submit, else from the data."""
    if job.get("profile"):
        return dict(job["profile"])
    return resolve_profile(RunParams.model_validate(job["params"]), inputs)[1].to_json()


def _plan_path(ctx: WorkerContext, job: dict[str, Any]) -> Path:
    return ctx.storage.checkpoint_dir(job["id"]) / "texture-plan.json"


def _part_path(ctx: WorkerContext, job: dict[str, Any], part: int) -> Path:
    return ctx.storage.checkpoint_dir(job["id"]) / f"texture-part-{part:05d}.npz"


def texture_plan(ctx: WorkerContext, job: dict[str, Any]) -> int:
    """The number of texture parts (at least one, empty when there are no images), with
    rectification decided once from the first pair so that every part agrees."""
    dataset, params, _ = _job_inputs(ctx, job)
    builder = new_texture_builder(dataset, _final_trajectory(ctx, job), params.texture)
    # A pair takes a tenth of a second or so: a part of 25 takes seconds, and a 1160-pair
    # drive has some 50 parts to spread over the workers.
    plan: dict[str, Any] = {
        "pairs": 0,
        "rectify": None,
        "part_pairs": ctx.settings.texture_part_pairs,
    }
    if builder is not None and builder.total > 0:
        plan.update(pairs=builder.total, rectify=builder.resolve_rectify())
    ctx.storage.write_bytes_atomic(_plan_path(ctx, job), json.dumps(plan).encode())
    return max(1, math.ceil(plan["pairs"] / plan["part_pairs"]))


# Per worker process, the last few jobs' final trajectory and road view: every part of a
# job needs them, and they cost a file read and a ray table each.
_PART_SETUP: OrderedDict[str, tuple[Trajectory, RoadView | None]] = OrderedDict()


def _final_trajectory(ctx: WorkerContext, job: dict[str, Any]) -> Trajectory:
    with np.load(_final_path(ctx, job)) as state:
        return Trajectory(state["trajectory_t_ns"], state["trajectory_poses"])


def _planned_builder(ctx: WorkerContext, job: dict[str, Any]) -> TextureBuilder | None:
    """A builder along the final trajectory with the plan's rectification (None: no
    texture), sharing the worker's road view of the job."""
    dataset, params, _ = _job_inputs(ctx, job)
    if job["id"] not in _PART_SETUP:
        _PART_SETUP[job["id"]] = (_final_trajectory(ctx, job), None)
        while len(_PART_SETUP) > _INPUTS_KEEP:
            _PART_SETUP.popitem(last=False)
    trajectory, view = _PART_SETUP[job["id"]]
    builder = new_texture_builder(dataset, trajectory, params.texture)
    if builder is None or builder.total == 0:
        return builder
    builder.rectify = json.loads(_plan_path(ctx, job).read_text())["rectify"]
    if view is None:
        _PART_SETUP[job["id"]] = (trajectory, builder.view())
    else:
        builder.use_view(view)
    return builder


def texture_part(ctx: WorkerContext, job: dict[str, Any], part: int) -> StepResult:
    """Part ``part`` of the job's pairs, split into ``parts_total`` parts as even as can be
    (planned once, so the same for every part whatever the workers' settings), into the
    part's own checkpoint. A part whose
    checkpoint exists (killed after writing it) is not run again."""
    path = _part_path(ctx, job, part)
    if not path.is_file():
        builder = _planned_builder(ctx, job)
        state: dict[str, np.ndarray] = {}
        if builder is not None and builder.total > 0:
            first, count = _pair_range(builder.total, int(job["parts_total"]), part)
            builder.done = first
            builder.run(count)
            state = builder.state_dict()
        with ctx.storage.atomic_file(path) as tmp, tmp.open("wb") as fh:
            np.savez(fh, **state)  # type: ignore[arg-type]  # numpy stub: kwds
    return StepResult(stage_done=False)


def _pair_range(pairs: int, parts: int, part: int) -> tuple[int, int]:
    """The first pair and the number of pairs of ``part``: the parts differ by at most one
    pair, so each is the same share of the stage (what its progress and ETA count)."""
    first = part * pairs // parts
    return first, (part + 1) * pairs // parts - first


def _merged_texture(ctx: WorkerContext, job: dict[str, Any]) -> TextureBuilder | None:
    """Every part's texture added into one builder, in part order."""
    builder = _planned_builder(ctx, job)
    if builder is None or builder.total == 0:
        return builder
    for part in range(int(job["parts_total"])):
        piece = _planned_builder(ctx, job)
        assert piece is not None
        with np.load(_part_path(ctx, job, part)) as state:
            piece.load_state_dict(dict(state))
        builder.merge(piece)
    return builder


def render(ctx: WorkerContext, job: dict[str, Any]) -> StepResult:
    """Write the artefacts from the stored final result and the merged texture parts; the
    frames become frames.zip. The merged texture goes to ``finish_run`` with no other
    reference, so its tiles are freed once the texture files are written."""
    result = _load_final(ctx, job)
    dataset, params, inputs = _job_inputs(ctx, job)
    frames = ctx.storage.frames_dir(job["id"])
    staging = ctx.storage.temp_path(f"artifacts-{job['id']}")
    staging.mkdir(parents=True)
    try:
        finish_run(
            staging,
            result,
            dataset,
            params,
            {k: float(v) for k, v in (job.get("timings_s") or {}).items()},
            inputs.odometry,
            frames if frames.is_dir() else None,
            _merged_texture(ctx, job),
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
