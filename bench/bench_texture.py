"""The texture stage against its matcher alone, for several matcher settings, on one drive.

    .venv/bin/python bench/bench_texture.py [--drive DIR | --duration 300 --seed 3]
        [--trajectory TUM] [--stride 1] [--variants default half ...]

For each variant of the texture settings, the stage runs over the drive's pairs (every
``--stride``-th) along the SLAM trajectory (``--trajectory``, else the engine is run once
with the default parameters), and prints seconds per pair, the colour error and coverage
against the generator's truth, and the matcher alone on the same pairs: the same SGBM call
on the same rectified rows, timed right after the stage's pairs (``--block`` at a time, as
a worker's part runs them: 1 gives the stage no read-ahead) so both see the same load.
Beside the wall-clock times, the process's CPU seconds per pair of each (all threads): the
work the stage adds, which a loaded machine blurs less than it blurs the wall clock.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from slam_core.config import RunParams
from slam_core.engine import SlamEngine
from slam_core.io.dataset import open_dataset
from slam_core.io.tum import read_tum
from slam_core.pipeline import prepare_inputs
from slam_core.texture import RoadView, TextureParams
from slam_core.texture_stage import TextureBuilder, read_raw, stereo_rig, texture_metrics
from slam_core.trajectory import Trajectory

VARIANTS: dict[str, dict[str, Any]] = {
    "default": {},
    "sgbm-5path": {"sgbm": {"mode": "sgbm"}},
    "block3": {"sgbm": {"block_size": 3}},
    "block7": {"sgbm": {"block_size": 7}},
    "disp0-128": {"sgbm": {"min_disparity": 0, "num_disparities": 128}},
    "half": {"match_scale": 2},
    "half-block3": {"match_scale": 2, "sgbm": {"block_size": 3}},
}


def matcher_alone(builder: TextureBuilder, view: RoadView, index: int) -> tuple[float, float]:
    """Seconds and process CPU seconds of the stage's SGBM call alone on pair ``index``
    (read, decoded, rectified and scaled outside the timers)."""
    _, left_path, right_path = builder.pairs[index]
    grays = [cv2.cvtColor(read_raw(p), cv2.COLOR_BAYER_BG2GRAY) for p in (left_path, right_path)]
    if view.rectified:
        grays = list(builder.rig.rectify_rows(grays[0], grays[1], view.row0, view.row1))
    else:
        grays = [g[view.row0 : view.row1] for g in grays]
    if view.scale > 1:
        size = (view.rays.shape[2], view.rays.shape[1])
        grays = [cv2.resize(g, size, interpolation=cv2.INTER_AREA) for g in grays]
    matcher = view.matcher()
    began, cpu = time.perf_counter(), time.process_time()
    matcher.compute(grays[0], grays[1])
    return time.perf_counter() - began, time.process_time() - cpu


def run_variant(
    drive: Path, trajectory: Trajectory, overrides: dict[str, Any], stride: int, block: int
) -> dict[str, Any]:
    dataset = open_dataset(drive)
    params = TextureParams.model_validate({**overrides, "image_stride": stride})
    rig = stereo_rig(dataset.calibration)
    assert rig is not None, "the drive has no stereo calibration"
    pairs = [(p.t_ns, p.left, p.right) for p in dataset.images]
    builder = TextureBuilder(pairs, rig, trajectory, params)
    view = builder.view()
    builder.run(1)  # warm-up: the kernel's first call loads it
    builder = TextureBuilder(pairs, rig, trajectory, params)
    builder.rectify = view.rectified
    matcher_s = stage_cpu = matcher_cpu = 0.0
    # The stage runs ``block`` pairs at a time as a worker's part does (the next pair is
    # read while one is matched), then the matcher alone on the same pairs.
    for first in range(0, builder.total, block):
        cpu = time.process_time()
        builder.run(block)
        stage_cpu += time.process_time() - cpu
        for i in range(first, builder.done):
            wall, cpu = matcher_alone(builder, view, i)
            matcher_s += wall
            matcher_cpu += cpu
    metrics = texture_metrics(builder.texture, dataset.root, trajectory.xy) or {}
    n = builder.processed
    return {
        "pairs": n,
        "rows": f"{view.row0}-{view.row1}",
        "disparities": f"{view.min_disparity}+{view.num_disparities}",
        "stage_s_per_pair": builder.seconds / n,
        "matcher_s_per_pair": matcher_s / n,
        "ratio": builder.seconds / matcher_s,
        "stage_cpu_s_per_pair": stage_cpu / n,
        "matcher_cpu_s_per_pair": matcher_cpu / n,
        "colour_mae": metrics.get("colour_mae"),
        "coverage": metrics.get("coverage"),
    }


def slam_trajectory(drive: Path) -> Trajectory:
    dataset = open_dataset(drive)
    params = RunParams(frame_every=0)
    engine = SlamEngine(prepare_inputs(dataset, params), params)
    engine.run()
    return engine.trajectory()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--drive", type=Path, help="a drive with stereo (else one is generated)")
    parser.add_argument("--duration", type=float, default=300.0)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--trajectory", type=Path, help="TUM trajectory to place the pairs")
    parser.add_argument("--stride", type=int, default=1, help="use every n-th pair")
    parser.add_argument(
        "--block", type=int, default=10, help="pairs per stage call (1: no read-ahead)"
    )
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--out", type=Path, default=Path("/tmp/bench-texture-drive"))
    args = parser.parse_args()
    drive = args.drive
    if drive is None:
        from slam_core.synth import SynthConfig, generate_drive

        drive = args.out
        if not (drive / "ground_truth.tum").is_file():
            generate_drive(drive, args.duration, args.seed, config=SynthConfig(stereo_images=True))
    trajectory = read_tum(args.trajectory) if args.trajectory else slam_trajectory(drive)
    print(
        f"drive {drive}, every {args.stride}. pair, {args.block} pairs per stage call, "
        f"threads {cv2.getNumThreads()}"
    )
    header = (
        "variant        rows     disp    stage s/pair  matcher s/pair  ratio  colour  cover"
        "  stage cpu  matcher cpu  cpu ratio"
    )
    print(header)
    for name in args.variants:
        r = run_variant(drive, trajectory, VARIANTS[name], args.stride, args.block)
        print(
            f"{name:14s} {r['rows']:8s} {r['disparities']:7s} {r['stage_s_per_pair']:12.4f}  "
            f"{r['matcher_s_per_pair']:14.4f}  {r['ratio']:5.2f}  {r['colour_mae']:6.2f}  "
            f"{r['coverage']:5.3f}  {r['stage_cpu_s_per_pair']:9.4f}  "
            f"{r['matcher_cpu_s_per_pair']:11.4f}  "
            f"{r['stage_cpu_s_per_pair'] / r['matcher_cpu_s_per_pair']:9.2f}",
            flush=True,
        )
    print(f"load: {' '.join(f'{x:.2f}' for x in np.loadtxt('/proc/loadavg', usecols=(0, 1, 2)))}")


if __name__ == "__main__":
    main()
