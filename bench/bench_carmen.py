"""SLAM on real laser scans: the CARMEN logs of the Intel Research Lab and UT Austin ACES.

Their poses are GMapping's corrected trajectory, a reference. Odometry is derived from it
with stated errors (slam_core.odometry.DriftModel: distance scale error, gyro-like heading
bias, distance noise, heading random walk), the engine runs on the real scans with that
odometry, then the pose-graph back end (``loop_closure``, through
``slam_core.backend.final_result`` as ``slam run`` and the worker do), and the trajectory
error (RMSE after SE(2) alignment, at the scan stamps) of the filter alone, of the final
trajectory and of the drifting odometry are printed for each log and seed.

    .venv/bin/python bench/bench_carmen.py [--seeds 0 1 2] [--maps-out docs/img]

Targets (issue 11): SLAM RMSE <= 0.1 m on both logs (GMapping's published relation error
on them is 0.06-0.07 m) and < 10 % of dead reckoning's. The back end's own figures
(keyframes, loops found and rejected by each test, seconds) are printed per run.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from slam_core.backend import final_result
from slam_core.calibration import Extrinsic
from slam_core.config import RunParams
from slam_core.engine import SlamEngine, SlamInputs
from slam_core.io.carmen import LIDAR_HEIGHT_M, read_carmen
from slam_core.io.convert import odometry_path
from slam_core.metrics import trajectory_error
from slam_core.odometry import DriftModel
from slam_core.profiles import resolve as resolve_profile

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "carmen"
DRIFT = DriftModel(scale_error=0.02, yaw_bias=0.002, distance_noise=0.02, yaw_noise=0.002)

# No settings of its own: the run takes the profile chosen from the log (slam_core.profiles:
# 'indoor' for these walking-speed laser logs), as `slam run LOG --out R` does; --params adds
# overrides on top.
PARAMS: dict[str, Any] = {}


def run_log(name: str, seed: int, params: dict[str, Any]) -> dict[str, Any]:
    """The engine and then ``final_result`` (the back end when ``loop_closure``), exactly as
    ``slam run`` does, on one log with drifting odometry of one seed."""
    log = read_carmen(SHARED / f"{name}-corrected.log.gz")
    odometry = odometry_path(log, DRIFT, seed).trajectory
    inputs = SlamInputs(
        scan_t=log.scan_t,
        ranges=log.ranges,
        beam_angles=log.beam_angles,
        lidar_extrinsic=Extrinsic(np.eye(3), np.array([log.laser_offset_x, 0.0, LIDAR_HEIGHT_M])),
        odometry=odometry,
    )
    run_params, choice = resolve_profile(RunParams.parse({**params, "seed": seed}), inputs)
    engine = SlamEngine(inputs, run_params)
    began = time.perf_counter()
    engine.run()
    seconds = time.perf_counter() - began
    began = time.perf_counter()
    trajectory, grid, stats = final_result(engine, run_params)
    backend_seconds = time.perf_counter() - began
    reference = log.reference
    front = trajectory_error(engine.trajectory(), reference)["aligned"]
    slam = trajectory_error(trajectory, reference)["aligned"]
    dead = trajectory_error(engine.odometry_at_scans(), reference)["aligned"]
    loops = stats.get("loop_closure", {})
    return {
        "log": name,
        "seed": seed,
        "profile": choice.name,
        "scans": int(log.scan_t.shape[0]),
        "seconds": round(seconds, 2),
        "backend_seconds": round(backend_seconds, 2),
        "filter_rmse": front["rmse"],  # type: ignore[index]
        "slam_rmse": slam["rmse"],  # type: ignore[index]
        "dead_reckoning_rmse": dead["rmse"],  # type: ignore[index]
        "ratio": slam["rmse"] / dead["rmse"],  # type: ignore[index]
        "loops": f"{loops.get('loops_active', '-')}/{loops.get('loops', '-')}",
        "loop_closure": loops,
        "trajectory": trajectory,
        "grid": grid,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--logs", nargs="+", default=["intel", "aces"])
    parser.add_argument(
        "--maps-out", type=Path, default=None, help="write occupancy PNGs of the first seed here"
    )
    parser.add_argument("--params", type=json.loads, default={}, help="RunParams overrides (JSON)")
    args = parser.parse_args()
    params = {**PARAMS, **args.params}
    print(f"drift model: {DRIFT}")
    print(f"run parameters: {params}")
    print(
        f"{'log':6} {'seed':>4} {'scans':>6} {'filter s':>8} {'back s':>7} {'filter m':>9} "
        f"{'SLAM m':>8} {'DR m':>8} {'ratio':>7} {'loops':>8}"
    )
    rows = []
    for name in args.logs:
        for seed in args.seeds:
            r = run_log(name, seed, params)
            rows.append(r)
            print(
                f"{name:6} {seed:4d} {r['scans']:6d} {r['seconds']:8.1f} "
                f"{r['backend_seconds']:7.1f} {r['filter_rmse']:9.3f} {r['slam_rmse']:8.3f} "
                f"{r['dead_reckoning_rmse']:8.3f} {r['ratio']:7.3f} {r['loops']:>8}",
                flush=True,
            )
            print(f"  back end: {json.dumps(r['loop_closure'])}", flush=True)
            if args.maps_out is not None and seed == args.seeds[0]:
                from slam_core.artifacts import map_image
                from slam_core.frames import write_png

                args.maps_out.mkdir(parents=True, exist_ok=True)
                write_png(
                    args.maps_out / f"carmen_{name}.png",
                    map_image(r["grid"].to_dense(), {"path": r["trajectory"].xy}),
                )
    for name in args.logs:
        sel = [r for r in rows if r["log"] == name]
        worst = max(r["slam_rmse"] for r in sel)
        ratio = max(r["ratio"] for r in sel)
        ok = worst <= 0.1 and ratio < 0.1
        print(
            f"{name}: worst SLAM RMSE {worst:.3f} m, worst ratio {ratio:.3f} "
            f"-> {'meets' if ok else 'MISSES'} the target (<= 0.1 m and < 10 % of DR)"
        )


if __name__ == "__main__":
    main()
