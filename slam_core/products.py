"""What a run makes besides the trajectory and the map: frames while the engine runs, the
texture stage, the video and preview, and the texture artefacts and metrics.

Both ``slam run`` (``pipeline.run_slam``) and the workers use these, with the same frame
schedule (a frame whenever the processed-scan count reaches a multiple of K, and one at the
end), so a chunked job and an uninterrupted run write the same files.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from slam_core.artifacts import TextureImage, write_run_files
from slam_core.engine import SlamEngine
from slam_core.frames import frame_caption, render_frame, write_png, write_preview, write_video
from slam_core.io.dataset import Dataset
from slam_core.rerun_log import write_recording
from slam_core.result import RunResult
from slam_core.summary import summarise
from slam_core.texture import TextureParams
from slam_core.texture_stage import (
    TextureBuilder,
    stereo_rig,
    texture_metrics,
    write_texture,
)
from slam_core.trajectory import Trajectory

FRAME_NAME = "frame_{:06d}.png"


def frame_path(folder: Path, scans_done: int) -> Path:
    return folder / FRAME_NAME.format(scans_done)


def write_engine_frame(engine: SlamEngine, folder: Path, max_side: int) -> Path:
    """The engine's current map, path so far and particles as a frame PNG."""
    folder.mkdir(parents=True, exist_ok=True)
    path = frame_path(folder, engine.scans_done)
    done = engine.scans_done
    trajectory_xy = engine.poses[:done, :2]
    stamps, stride = engine.inputs.scan_t, engine.params.scan_stride
    elapsed = (int(stamps[(done - 1) * stride]) - int(stamps[0])) / 1e9 if done else 0.0
    caption = frame_caption(elapsed, done, engine.n_scans)
    frame = render_frame(engine.grid, trajectory_xy, engine.particles, max_side, caption=caption)
    write_png(path, frame)
    return path


def run_with_frames(
    engine: SlamEngine,
    max_scans: int | None,
    frames_dir: Path | None,
    every: int,
    max_side: int = 1024,
    progress: Callable[[int], None] | None = None,
    timings: dict[str, float] | None = None,
) -> int:
    """``engine.run(max_scans)``, stopping at every multiple of ``every`` processed scans to
    write a frame (and at the very end of the run). Returns the scans processed; adds the
    seconds of the filter (``engine``) and of the frames (``frames``) to ``timings``."""
    target = (
        engine.n_scans if max_scans is None else min(engine.n_scans, engine.scans_done + max_scans)
    )
    processed = 0
    filter_s = frames_s = 0.0
    while engine.scans_done < target:
        stop = target
        if frames_dir is not None and every > 0:
            stop = min(target, (engine.scans_done // every + 1) * every)
        began = time.perf_counter()
        processed += engine.run(stop - engine.scans_done, progress=progress)
        drawn = time.perf_counter()
        filter_s += drawn - began
        at_mark = frames_dir is not None and every > 0 and engine.scans_done % every == 0
        if frames_dir is not None and (at_mark or engine.done):
            write_engine_frame(engine, frames_dir, max_side)
            frames_s += time.perf_counter() - drawn
    if timings is not None:
        timings["engine"] = timings.get("engine", 0.0) + filter_s
        timings["frames"] = timings.get("frames", 0.0) + frames_s
    return processed


def new_texture_builder(
    dataset: Dataset, trajectory: Trajectory, params: TextureParams
) -> TextureBuilder | None:
    """A texture builder when the dataset has images and a stereo calibration, else None."""
    if not params.enabled or not dataset.images:
        return None
    rig = stereo_rig(dataset.calibration)
    if rig is None:
        return None
    pairs = [(p.t_ns, p.left, p.right) for p in dataset.images]
    return TextureBuilder(pairs, rig, trajectory, params)


def texture_products(
    out_dir: Path, builder: TextureBuilder, dataset: Dataset, trajectory: Trajectory
) -> tuple[list[Path], dict[str, Any], TextureImage | None]:
    """texture.png/.npy/.json, the texture summary, and the texture as a picture for the
    map files (None when no road point was found)."""
    stats = builder.stats()
    if builder.texture.cells_covered() == 0:
        stats["error"] = "no road points were found in the images"
        return [], stats, None
    metrics = texture_metrics(builder.texture, dataset.root, trajectory.xy)
    if metrics is not None:
        stats["metrics"] = metrics
    image = (*builder.texture.mean_image(), builder.texture.resolution)
    return write_texture(out_dir, *image), stats, image


def write_video_products(frames_dir: Path, out_dir: Path, fps: float) -> list[Path]:
    """slam.mp4 (H.264) and preview.webp from the frames, in frame order."""
    frames = sorted(frames_dir.glob("frame_*.png"))
    if not frames:
        return []
    return [
        write_video(frames, out_dir / "slam.mp4", fps=fps),
        write_preview(frames, out_dir / "preview.webp"),
    ]


def finish_run(
    out_dir: Path,
    result: RunResult,
    dataset: Dataset,
    params: Any,
    timings: dict[str, float],
    odometry: Trajectory,
    frames_dir: Path | None,
    builder: TextureBuilder | None,
) -> list[Path]:
    """Every artefact of a finished run in ``out_dir``: texture, video and preview, the
    Rerun recording when ``params.rerun``, then trajectories, map files and the summary
    with all their facts (``artifacts.write_run_files``). ``frames_dir`` may lie inside
    ``out_dir`` (``slam run``) or not. Each stage has its own figure in
    ``timings_s``: ``render`` is the files, not the video or the texture pairs. The builder
    is let go once its texture is written: a caller keeping no reference to it frees the
    texture's tiles before the map pictures are drawn."""
    began = time.perf_counter()
    trajectory, grid, _ = result
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = summarise(result, dataset, params, timings, odometry)
    timing = summary.setdefault("timings_s", {})
    paths: list[Path] = []
    texture = None
    added = 0.0
    if builder is not None:
        tex_paths, tex_stats, texture = texture_products(out_dir, builder, dataset, trajectory)
        paths += tex_paths
        # Timings vary from run to run; they live with the others, the rest is reproducible.
        timing["texture"] = tex_stats.pop("seconds")
        timing["texture_per_pair"] = tex_stats.pop("seconds_per_pair")
        added += timing["texture"]
        summary["texture"] = tex_stats
        # The tiles' sums are done with (the mean image is what the map files use): a
        # caller that does not keep the builder (the render stage) gets their memory back.
        builder = None
    video_s = 0.0
    if frames_dir is not None:
        started = time.perf_counter()
        frames = sorted(frames_dir.glob("frame_*.png"))
        video = write_video_products(frames_dir, out_dir, params.video_fps) if params.video else []
        paths += video
        summary["frames"] = {
            "count": len(frames),
            "every_scans": params.frame_every,
            "video": [p.name for p in video],
        }
        video_s = time.perf_counter() - started
        timing["video"] = round(video_s, 3)
    dead_reckoning = Trajectory(trajectory.t_ns.copy(), odometry.interpolate(trajectory.t_ns))
    rerun_s = 0.0
    if params.rerun:
        started = time.perf_counter()
        paths.append(
            write_recording(out_dir / "run.rrd", dataset, trajectory, dead_reckoning, grid, params)
        )
        rerun_s = time.perf_counter() - started
        timing["rerun"] = round(rerun_s, 3)
    # The files' own time is known only once written; the summary is written with them, so
    # it carries the time up to here (pictures and files after this are a few ms).
    timing["render"] = round(time.perf_counter() - began - video_s - rerun_s, 3)
    timing["total"] = timing.get("total", 0.0) + added + video_s + rerun_s + timing["render"]
    if timing["total"] > 0:
        summary.setdefault("scans_per_second", {})["end_to_end"] = (
            summary.get("scans_processed", 0) / timing["total"]
        )
    return write_run_files(out_dir, trajectory, dead_reckoning, grid, summary, texture) + paths
