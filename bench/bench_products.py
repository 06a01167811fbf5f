"""What frames, video and texture add to a run: the same drive run with and without them.

    .venv/bin/python bench/bench_products.py [--duration 300] [--seed 5]

Prints the engine time, the time of the frames (drawn inside the engine loop), of the
video and preview, and of the texture stage per image pair, with the texture metrics.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

RUN = """
import json, sys, time
from pathlib import Path
from slam_core.config import RunParams
from slam_core.pipeline import run_slam
params = RunParams(**json.loads(sys.argv[3]))
t = time.perf_counter()
s = run_slam(Path(sys.argv[1]), Path(sys.argv[2]), params, progress=False)
s["wall_s"] = time.perf_counter() - t
keys = ("timings_s", "texture", "frames", "wall_s", "scans_processed")
print(json.dumps({k: s.get(k) for k in keys}))
"""


def run(drive: Path, out: Path, params: dict[str, Any]) -> dict[str, Any]:
    proc = subprocess.run(
        [sys.executable, "-c", RUN, str(drive), str(out), json.dumps(params)],
        check=True,
        capture_output=True,
        text=True,
    )
    return dict(json.loads(proc.stdout.strip().splitlines()[-1]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--duration", type=float, default=300.0)
    parser.add_argument("--seed", type=int, default=5)
    args = parser.parse_args()
    from slam_core.synth import SynthConfig, generate_drive

    with tempfile.TemporaryDirectory() as tmp:
        drive = Path(tmp) / "drive"
        generate_drive(drive, args.duration, args.seed, config=SynthConfig(stereo_images=True))
        bare = run(drive, Path(tmp) / "bare", {"frame_every": 0, "texture": {"enabled": False}})
        full = run(drive, Path(tmp) / "full", {})
    # ``engine`` is the filter alone; the frames drawn inside its loop have their own figure.
    eb = bare["timings_s"]["engine"] + bare["timings_s"].get("frames", 0.0)
    ef = full["timings_s"]["engine"] + full["timings_s"].get("frames", 0.0)
    tex, tf = full["texture"], full["timings_s"]
    print(
        f"drive: {args.duration:.0f} s, seed {args.seed}, {full['scans_processed']} scans, "
        f"{tex['pairs']} stereo pairs"
    )
    print(
        f"engine without frames: {eb:.1f} s; with a frame every 500 scans: {ef:.1f} s "
        f"(+{ef - eb:.1f} s, {100 * (ef - eb) / eb:.1f} %; {full['frames']['count']} frames)"
    )
    print(f"video + preview: {tf['video']:.2f} s")
    print(
        f"texture: {tf['texture']:.1f} s, {tf['texture_per_pair']:.3f} s per pair "
        f"({tex['road_points']} road points, {tex['cells_covered']} cells)"
    )
    metrics = tex.get("metrics", {})
    print(
        f"texture metrics: coverage {metrics.get('coverage', 0):.3f} of road cells within "
        f"20 m, colour MAE {metrics.get('colour_mae', float('nan')):.1f} / 255"
    )
    print(f"whole run: {bare['wall_s']:.1f} s bare, {full['wall_s']:.1f} s with everything")


if __name__ == "__main__":
    main()
