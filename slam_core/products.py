"""What a run makes besides the trajectory and the map: frames while the engine runs, the
texture stage, the video and preview, and the texture artefacts and metrics.

Both ``slam run`` (``pipeline.run_slam``) and the workers use these, with the same frame
schedule (a frame whenever the processed-scan count reaches a multiple of K, and one at the
end), so a chunked job and an uninterrupted run write the same files.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

from slam_core.artifacts import TextureImage, write_run_data, write_summary
from slam_core.engine import SlamEngine
from slam_core.frames import (
    VideoStream,
    draw_frame,
    frame_caption,
    frame_view,
    write_png,
    write_video_and_preview,
)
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


def engine_frame(
    engine: SlamEngine, folder: Path, max_side: int, video: VideoStream | None = None
) -> Callable[[], Path]:
    """The engine's current map, path so far and particles, taken now; the returned call
    draws them, writes the frame PNG (and gives it to ``video``), and may run while the
    engine moves on."""
    folder.mkdir(parents=True, exist_ok=True)
    path = frame_path(folder, engine.scans_done)
    done = engine.scans_done
    trajectory_xy = engine.poses[:done, :2].copy()
    particles = engine.particles.copy()
    stamps, stride = engine.inputs.scan_t, engine.params.scan_stride
    elapsed = (int(stamps[(done - 1) * stride]) - int(stamps[0])) / 1e9 if done else 0.0
    caption = frame_caption(elapsed, done, engine.n_scans)
    view = frame_view(engine.grid, max_side)

    def draw() -> Path:
        rgb = draw_frame(view, trajectory_xy, particles, caption=caption)
        write_png(path, rgb)
        if video is not None:
            video.add(rgb)
        return path

    return draw


def write_engine_frame(engine: SlamEngine, folder: Path, max_side: int) -> Path:
    """The engine's current map, path so far and particles as a frame PNG."""
    return engine_frame(engine, folder, max_side)()


def run_with_frames(
    engine: SlamEngine,
    max_scans: int | None,
    frames_dir: Path | None,
    every: int,
    max_side: int = 1024,
    progress: Callable[[int], None] | None = None,
    timings: dict[str, float] | None = None,
    video: VideoStream | None = None,
) -> int:
    """``engine.run(max_scans)``, stopping at every multiple of ``every`` processed scans to
    write a frame (and at the very end of the run). Returns the scans processed once every
    frame is written; adds the seconds of the filter (``engine``) and those the frames
    kept it waiting (``frames``) to ``timings``.

    A frame's map is taken at its scan; it is drawn and written on a thread while the
    filter (compiled kernels that release the GIL) goes on, one frame at a time, and
    given to ``video`` in order."""
    target = (
        engine.n_scans if max_scans is None else min(engine.n_scans, engine.scans_done + max_scans)
    )
    processed = 0
    filter_s = frames_s = 0.0
    with ThreadPoolExecutor(max_workers=1) as painter:
        drawing: Future[Path] | None = None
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
                draw = engine_frame(engine, frames_dir, max_side, video)
                if drawing is not None:
                    drawing.result()
                drawing = painter.submit(draw)
                frames_s += time.perf_counter() - drawn
        waited = time.perf_counter()
        if drawing is not None:
            drawing.result()
        frames_s += time.perf_counter() - waited
    if timings is not None:
        timings["engine"] = timings.get("engine", 0.0) + filter_s
        timings["frames"] = timings.get("frames", 0.0) + frames_s
    return processed


def frames_ahead(engine: SlamEngine, every: int) -> int:
    """How many frames ``run_with_frames`` writes from here to the end: one at every
    multiple of ``every`` processed scans, and one at the end."""
    left = engine.n_scans - engine.scans_done
    if every <= 0 or left <= 0:
        return 0
    return engine.n_scans // every - engine.scans_done // every + (engine.n_scans % every > 0)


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
    return write_video_and_preview(frames, out_dir / "slam.mp4", out_dir / "preview.webp", fps)


def _timed_video(frames_dir: Path, out_dir: Path, fps: float) -> tuple[list[Path], float]:
    began = time.perf_counter()
    return write_video_products(frames_dir, out_dir, fps), time.perf_counter() - began


def finish_run(
    out_dir: Path,
    result: RunResult,
    dataset: Dataset,
    params: Any,
    timings: dict[str, float],
    odometry: Trajectory,
    frames_dir: Path | None,
    builder: TextureBuilder | None,
    video: VideoStream | None = None,
) -> list[Path]:
    """Every artefact of a finished run in ``out_dir``: texture, video and preview, the
    Rerun recording when ``params.rerun``, then trajectories, map files and the summary
    with all their facts (``artifacts.write_run_files``). ``frames_dir`` may lie inside
    ``out_dir`` (``slam run``) or not. Each stage has its own figure in
    ``timings_s``: ``render`` is the files, not the video or the texture pairs; the video
    is encoded on a thread (ffmpeg in its own processes) while the files are written, so
    ``total`` counts that stretch once. The builder is let go once its texture is written:
    a caller keeping no reference to it frees the texture's tiles before the map pictures
    are drawn. ``video``: the video and preview already encoded while the frames were drawn
    (closed), whose seconds are the ones it added to the frames' thread."""
    began = time.perf_counter()
    trajectory, grid, _ = result
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = summarise(result, dataset, params, timings, odometry)
    timing = summary.setdefault("timings_s", {})
    frames = sorted(frames_dir.glob("frame_*.png")) if frames_dir is not None else []
    with ThreadPoolExecutor(max_workers=1) as pool:
        encoding = None
        if video is not None:
            encoding = pool.submit(lambda: (video.paths, video.seconds))
        elif frames_dir is not None and params.video and frames:
            encoding = pool.submit(_timed_video, frames_dir, out_dir, params.video_fps)
        paths, texture, texture_s = _texture_files(out_dir, builder, dataset, trajectory, summary)
        builder = None  # see the docstring: the texture's tiles can go
        if texture_s is not None:
            timing["texture"], timing["texture_per_pair"] = texture_s
        if frames_dir is not None:
            summary["frames"] = {
                "count": len(frames),
                "every_scans": params.frame_every,
                "video": ["slam.mp4", "preview.webp"] if encoding is not None else [],
            }
        dead_reckoning = Trajectory(trajectory.t_ns.copy(), odometry.interpolate(trajectory.t_ns))
        rerun: list[Path] = []
        rerun_s = 0.0
        if params.rerun:
            started = time.perf_counter()
            rerun.append(
                write_recording(
                    out_dir / "run.rrd", dataset, trajectory, dead_reckoning, grid, params
                )
            )
            rerun_s = time.perf_counter() - started
        files = write_run_data(out_dir, trajectory, dead_reckoning, grid, texture)
        timing["render"] = round(time.perf_counter() - began - rerun_s, 3)
        if frames_dir is not None:
            video_paths, video_s = encoding.result() if encoding is not None else ([], 0.0)
            paths += video_paths
            timing["video"] = round(video_s, 3)
        if params.rerun:
            timing["rerun"] = round(rerun_s, 3)
    added = texture_s[0] if texture_s is not None else 0.0
    timing["total"] = timing.get("total", 0.0) + added + time.perf_counter() - began
    if timing["total"] > 0:
        summary.setdefault("scans_per_second", {})["end_to_end"] = (
            summary.get("scans_processed", 0) / timing["total"]
        )
    return [*files, write_summary(out_dir, summary), *paths, *rerun]


def _texture_files(
    out_dir: Path,
    builder: TextureBuilder | None,
    dataset: Dataset,
    trajectory: Trajectory,
    summary: dict[str, Any],
) -> tuple[list[Path], TextureImage | None, tuple[float, float | None] | None]:
    """The texture artefacts, the texture as a picture for the map files, and the stage's
    (seconds, seconds per pair); the texture summary goes into ``summary``."""
    if builder is None:
        return [], None, None
    paths, stats, texture = texture_products(out_dir, builder, dataset, trajectory)
    # Timings vary from run to run; they live with the others, the rest is reproducible.
    seconds = (stats.pop("seconds"), stats.pop("seconds_per_pair"))
    summary["texture"] = stats
    return paths, texture, seconds
