"""A whole SLAM run: dataset in, artefacts out (what ``slam run`` and the workers call).

``prepare_inputs`` turns a loaded dataset into engine inputs, ``SlamEngine`` does the work
(possibly in chunks, in several processes), ``write_artifacts`` writes the files and the
summary. ``run_slam`` chains the three with a progress bar.
"""

from __future__ import annotations

import contextlib
import json
import time
from pathlib import Path
from typing import Any

from tqdm import tqdm

from slam_core.artifacts import write_run_files
from slam_core.backend import final_result
from slam_core.config import RunParams
from slam_core.engine import SlamEngine, SlamInputs
from slam_core.errors import SlamError
from slam_core.frames import VideoStream
from slam_core.io.dataset import Dataset, open_dataset
from slam_core.motion import gyro_noise_of, odometry_of
from slam_core.products import finish_run, frames_ahead, new_texture_builder, run_with_frames
from slam_core.profiles import resolve as resolve_profile
from slam_core.result import RunResult
from slam_core.summary import summarise
from slam_core.trajectory import Trajectory


def prepare_inputs(
    dataset: Dataset, params: RunParams, odometry: Trajectory | None = None
) -> SlamInputs:
    """Engine inputs of a dataset: scans, beam layout, lidar extrinsic, odometry.

    ``odometry`` defaults to the dataset's dead reckoning (encoders + gyro); any other
    source (e.g. a CARMEN log's odometry) can be passed instead.
    """
    odo = odometry_of(dataset) if odometry is None else odometry
    return SlamInputs(
        scan_t=dataset.lidar_t,
        ranges=dataset.lidar_ranges,
        beam_angles=dataset.beam_angles(),
        lidar_extrinsic=dataset.calibration.vehicle_to_lidar,
        odometry=odo,
        meta={"root": str(dataset.root)},
        gyro_noise=gyro_noise_of(dataset),
    )


def write_artifacts(
    result: RunResult,
    dataset: Dataset,
    params: RunParams,
    out_dir: str | Path,
    timings: dict[str, float],
    odometry: Trajectory | None = None,
) -> list[Path]:
    """Write every artefact of a finished (or partial) run into ``out_dir``; returns paths."""
    odo = odometry_of(dataset) if odometry is None else odometry
    traj, grid, _ = result
    summary = summarise(result, dataset, params, timings, odo)
    dr = Trajectory(traj.t_ns.copy(), odo.interpolate(traj.t_ns))
    return write_run_files(Path(out_dir), traj, dr, grid, summary)


def _video_stream(
    out: Path, frames: Path | None, params: RunParams, n_frames: int
) -> VideoStream | None:
    """The video encoded while the frames are drawn, when there is one to make and the
    frames folder holds no frames of an earlier run (those would be in the video too:
    ``finish_run`` then encodes from the folder as before)."""
    if not params.video or frames is None or n_frames == 0:
        return None
    if frames.is_dir() and any(frames.glob("frame_*.png")):
        return None
    out.mkdir(parents=True, exist_ok=True)
    return VideoStream(out / "slam.mp4", out / "preview.webp", n_frames, params.video_fps)


def run_slam(
    dataset_path: str | Path, out_dir: str | Path, params: RunParams, progress: bool = True
) -> dict[str, Any]:
    """Open the dataset, run SLAM over it (a frame every ``frame_every`` scans), build the
    texture from its stereo pairs, write every artefact; returns the summary."""
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    dataset = open_dataset(dataset_path)
    t1 = time.perf_counter()
    timings["load"] = t1 - t0
    odometry = odometry_of(dataset)
    inputs = prepare_inputs(dataset, params, odometry)
    params, choice = resolve_profile(params, inputs)
    engine = SlamEngine(inputs, params)
    t2 = time.perf_counter()
    timings["prepare"] = t2 - t1
    out = Path(out_dir)
    frames = out / "frames" if params.frame_every > 0 else None
    video = _video_stream(out, frames, params, frames_ahead(engine, params.frame_every))
    try:
        with tqdm(
            total=engine.n_scans, unit="scan", disable=not progress, desc="slam", smoothing=0.05
        ) as bar:
            run_with_frames(
                engine,
                None,
                frames,
                params.frame_every,
                params.frame_max_side,
                progress=bar.update,
                timings=timings,
                video=video,
            )
        t3 = time.perf_counter()
        result = final_result(engine, params)
        timings["backend"] = time.perf_counter() - t3
    except BaseException:
        if video is not None:
            with contextlib.suppress(SlamError):  # its own error would hide the run's
                video.close()
        raise
    if video is not None:
        # ffmpeg has encoded the last frames in its own processes while the back end ran
        video.close()
    result.stats["profile"] = choice.to_json()
    builder = new_texture_builder(dataset, result.trajectory, params.texture)
    if builder is not None:
        with tqdm(total=builder.total, unit="pair", disable=not progress, desc="texture") as bar:
            builder.run(progress=bar.update)
    paths = finish_run(out, result, dataset, params, timings, odometry, frames, builder, video)
    summary: dict[str, Any] = json.loads((out / "summary.json").read_text())
    summary["files"] = [str(p) for p in paths]
    return summary
