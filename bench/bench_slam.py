"""Benchmark of the SLAM engine on generated drives: speed, memory, scaling, accuracy.

    .venv/bin/python bench/bench_slam.py speed     # full-length drive, 100 particles, 0.2 m
    .venv/bin/python bench/bench_slam.py sweep     # particles 25..200, resolution 1..0.1 m
    .venv/bin/python bench/bench_slam.py accuracy  # the matrix: worlds x lidar rates x seeds
    .venv/bin/python bench/bench_slam.py ablation --accuracy-duration 300  # model variants
    .venv/bin/python bench/bench_slam.py synth     # generation time per world and lidar rate
    .venv/bin/python bench/bench_slam.py table --json-in ROWS.json  # the matrix table again

The accuracy matrix runs every world (city, grid, suburb, mixed) at lidar rates 20 and
100 Hz on seeds 1, 2, 3, 600 s each, with RunParams() (plus ``--set``); each seed has its
own top speed, wheel-diameter error and gyro bias (SEED_DRIVES) so no cell is a friendly
one. Filters: ``--worlds``, ``--hz``, ``--seeds``, ``--duration``. Every configuration
runs end to end (open dataset, odometry, engine, artefacts) through run_slam in its own
process, so its peak memory (ru_maxrss) is its own. Drives are generated once into
``--cache`` per generator version and reused. ``--set key=value`` overrides RunParams
fields (JSON values); ``--json-out FILE`` writes every row (after each cell, so a run
cut short keeps what finished).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from child import run_json_child

from slam_core.synth import SynthConfig
from slam_core.synth.config import WORLDS

ROOT = Path(__file__).resolve().parents[1]


def generator_fingerprint() -> str:
    """Short hash of the generator's source: a cached drive is reused only while the code
    that made it is unchanged (a stale cache once gave figures on outdated drives)."""
    h = hashlib.sha256()
    for src in sorted((ROOT / "slam_core" / "synth").glob("*.py")):
        h.update(src.read_bytes())
    return h.hexdigest()[:10]


def ensure_drive(
    cache: Path, duration_s: float, seed: int, config: SynthConfig | None = None
) -> Path:
    """A generated drive of ``duration_s`` seconds (made once per generator version and
    config, then reused); ``config`` None is the default city drive."""
    from slam_core.synth import generate_drive

    name = f"drive_{int(duration_s)}s_seed{seed}_{generator_fingerprint()}"
    if config is not None:
        digest = hashlib.sha256(json.dumps(config.to_json(), sort_keys=True).encode())
        name = f"drive_{config.world}_{config.lidar_hz:g}hz_{name[6:]}_{digest.hexdigest()[:8]}"
    path = cache / name
    if not (path / "ground_truth.tum").is_file():
        # Written aside and renamed, so benchmarks sharing a cache never read a half drive.
        t0 = time.perf_counter()
        part = cache / f".{name}.{os.getpid()}"
        shutil.rmtree(part, ignore_errors=True)
        generate_drive(part, duration_s, seed, config)
        if path.is_dir() and not (path / "ground_truth.tum").is_file():
            shutil.rmtree(path, ignore_errors=True)  # a half drive an interrupted run left
        try:
            part.rename(path)
        except OSError:  # another process finished the same drive first
            shutil.rmtree(part)
        print(f"generated {path} in {time.perf_counter() - t0:.1f} s", flush=True)
    return path


def run_one(dataset: Path, overrides: dict[str, Any]) -> dict[str, Any]:
    """Run ``run_slam`` in a fresh process; returns the figures of its summary."""
    # The relative pose error (not in summary.json yet) from the run's trajectories.
    code = (
        "import json, sys, tempfile, time\n"
        "from pathlib import Path\n"
        "from slam_core.config import RunParams\n"
        "from slam_core.io.tum import read_tum\n"
        "from slam_core.metrics import relative_pose_error\n"
        "from slam_core.pipeline import run_slam\n"
        "params = RunParams(**json.loads(sys.argv[2]))\n"
        "truth = Path(sys.argv[1]) / 'ground_truth.tum'\n"
        "with tempfile.TemporaryDirectory() as out:\n"
        "    t0 = time.perf_counter()\n"
        "    s = run_slam(sys.argv[1], out, params, progress=False)\n"
        "    s['bench_wall_s'] = time.perf_counter() - t0\n"
        "    if truth.is_file():\n"
        "        ref = read_tum(truth)\n"
        "        s['bench_rpe'] = {k: relative_pose_error(read_tum(Path(out) / f), ref)\n"
        "                          for k, f in (('slam', 'trajectory.tum'),\n"
        "                                       ('dead_reckoning', 'dead_reckoning.tum'))}\n"
        "print(json.dumps(s))\n"
    )
    s = run_json_child(
        code, [str(dataset), json.dumps(overrides)], f"run failed ({overrides})", cwd=ROOT
    )
    stages = s["timings_s"]["engine_stages"]
    te = s.get("trajectory_error", {})
    return {
        "params": overrides,
        "scans": s["scans_processed"],
        "scans_per_s_end_to_end": s["scans_per_second"]["end_to_end"],
        "scans_per_s_engine": s["scans_per_second"]["engine"],
        "peak_memory_mb": s["peak_memory_mb"],
        "timings_s": {k: v for k, v in s["timings_s"].items() if k != "engine_stages"},
        "stages_s": stages,
        "updates": s["filter"]["updates"],
        "resamples": s["filter"]["resamples"],
        "neff_mean": s["filter"]["neff"]["mean"],
        "odo_scale": s["filter"].get("odo_scale"),
        "slam_rmse": te.get("slam", {}).get("aligned", {}).get("rmse"),
        "dr_rmse": te.get("dead_reckoning", {}).get("aligned", {}).get("rmse"),
        "slam_raw_rmse": te.get("slam", {}).get("raw", {}).get("rmse"),
        "dr_raw_rmse": te.get("dead_reckoning", {}).get("raw", {}).get("rmse"),
        "rpe": s.get("bench_rpe"),
        "wall_s": s["bench_wall_s"],
        "loop_closure": s["filter"].get("loop_closure"),
    }


def _print_row(label: str, r: dict[str, Any]) -> None:
    st = r["stages_s"]
    total = sum(st.values()) or 1.0
    split = " ".join(f"{k}={100 * v / total:.0f}%" for k, v in st.items())
    err = ""
    if r["slam_rmse"] is not None:
        err = f" slam={r['slam_rmse']:.2f} m dr={r['dr_rmse']:.2f} m"
    print(
        f"{label:<22} scans={r['scans']:>6} e2e={r['scans_per_s_end_to_end']:7.0f} scans/s "
        f"engine={r['scans_per_s_engine']:7.0f} scans/s peak={r['peak_memory_mb']:6.0f} MB "
        f"[{split}]{err}",
        flush=True,
    )


def cmd_speed(args: argparse.Namespace, overrides: dict[str, Any]) -> list[dict[str, Any]]:
    # --gyro-bias-deg-h: the same drive with a good gyro (the car profile's good-gyro
    # settings need a drift of 30 deg/h or less; the generator's default draws 31-62)
    config = None
    if args.gyro_bias_deg_h is not None:
        config = SynthConfig().with_gyro_bias_deg_h(args.gyro_bias_deg_h)
    drive = ensure_drive(args.cache, args.duration or 1160.0, args.seed, config)
    params = {"particles": 100, "resolution": 0.2, "scan_stride": 1, **overrides}
    r = run_one(drive, params)
    _print_row("full drive", r)
    print(json.dumps(r, indent=2))
    return [r]


def cmd_sweep(args: argparse.Namespace, overrides: dict[str, Any]) -> list[dict[str, Any]]:
    drive = ensure_drive(args.cache, args.sweep_duration, args.seed)
    rows = []
    for n in (25, 50, 100, 200):
        r = run_one(drive, {"resolution": 0.2, **overrides, "particles": n})
        _print_row(f"particles={n}", r)
        rows.append(r)
    for res in (1.0, 0.5, 0.2, 0.1):
        r = run_one(drive, {"particles": 100, **overrides, "resolution": res})
        _print_row(f"resolution={res}", r)
        rows.append(r)
    return rows


# Drive settings per seed (seeds beyond 3 cycle): top speeds 10-15 m/s, wheel-diameter
# errors up to 1 %, gyro biases up to 20 deg/h (issue 11's ranges), none of them mild on
# all three at once. wheel_error and gyro_bias_deg_h are the largest |value| drawn
# (SynthConfig.with_wheel_error / with_gyro_bias_deg_h).
SEED_DRIVES: tuple[dict[str, float], ...] = (
    {"speed_max_mps": 10.0, "wheel_error": 0.010, "gyro_bias_deg_h": 10.0},
    {"speed_max_mps": 12.5, "wheel_error": 0.005, "gyro_bias_deg_h": 20.0},
    {"speed_max_mps": 15.0, "wheel_error": 0.0075, "gyro_bias_deg_h": 15.0},
)
MATRIX_WORLDS = ("city", "grid", "suburb", "mixed")
MATRIX_HZ = (20.0, 100.0)


def matrix_config(world: str, hz: float, seed: int, knobs_by_seed: bool = True) -> SynthConfig:
    """The drive of one matrix cell: ``world`` at ``hz`` with the seed's settings (or
    the generator's defaults, without ``knobs_by_seed``)."""
    if not knobs_by_seed:
        return SynthConfig(world=world, lidar_hz=hz)  # type: ignore[arg-type]
    knobs = SEED_DRIVES[(seed - 1) % len(SEED_DRIVES)]
    config = SynthConfig(world=world, lidar_hz=hz, speed_max_mps=knobs["speed_max_mps"])  # type: ignore[arg-type]
    return config.with_wheel_error(knobs["wheel_error"]).with_gyro_bias_deg_h(
        knobs["gyro_bias_deg_h"]
    )


def drive_truth(drive: Path) -> dict[str, float]:
    """The drive's drawn errors (synth.json): wheel-diameter errors in %, gyro bias in
    deg/h, route length in m, and the distance scale that corrects the odometry (the mean
    of the wheels' true over nominal diameter)."""
    record = json.loads((drive / "synth.json").read_text())
    true, nominal = record["true"], record["nominal"]
    ratios = [true[f"{w}_diameter_m"] / nominal[f"{w}_diameter_m"] for w in ("left", "right")]
    return {
        "distance_scale": sum(ratios) / 2,
        "left_wheel_error_pct": 100 * (true["left_diameter_m"] / nominal["left_diameter_m"] - 1),
        "right_wheel_error_pct": 100 * (true["right_diameter_m"] / nominal["right_diameter_m"] - 1),
        "gyro_bias_deg_h": true["gyro_bias_rad_s"] * 180.0 / 3.141592653589793 * 3600.0,
        "route_m": record["route"]["length_m"],
        "speed_max_mps": record["config"]["speed_max_mps"],
    }


def cmd_accuracy(args: argparse.Namespace, overrides: dict[str, Any]) -> list[dict[str, Any]]:
    """The matrix, seed by seed (so a run cut short still covers every world and rate)."""
    duration = args.duration or args.accuracy_duration
    rows: list[dict[str, Any]] = []
    for seed in args.seeds:
        for world in args.worlds:
            for hz in args.hz:
                config = matrix_config(world, hz, seed, not args.generator_defaults)
                # The generator's default drive keeps its cache name (and its figures).
                default = config == SynthConfig()
                drive = ensure_drive(args.cache, duration, seed, None if default else config)
                r = run_one(drive, dict(overrides))
                r.update(
                    world=world, hz=hz, seed=seed, duration_s=duration, drive=drive_truth(drive)
                )
                r["ratio"] = r["slam_rmse"] / r["dr_rmse"]
                rows.append(r)
                print(_matrix_line(r), flush=True)
                if args.json_out:
                    args.json_out.write_text(json.dumps(rows, indent=2))
    print_matrix(rows)
    return rows


_COLUMNS = (
    # header, width, value of a row, worst is the max (else the min)
    ("DR m", 6, lambda r: r["dr_rmse"], True),
    ("SLAM m", 6, lambda r: r["slam_rmse"], True),
    ("SLAM/DR", 7, lambda r: r["ratio"], True),
    ("raw m", 6, lambda r: r["slam_raw_rmse"], True),
    ("RPE %", 6, lambda r: r["rpe"]["slam"]["translation_pct"], True),
    ("deg/100m", 8, lambda r: r["rpe"]["slam"]["rotation_deg_per_100m"], True),
    ("time s", 7, lambda r: r["wall_s"], True),
    ("scans/s", 7, lambda r: r["scans_per_s_end_to_end"], False),
)


def _cell(r: dict[str, Any]) -> str:
    return f"{r['world']} {r['hz']:g} Hz s{r['seed']}"


def _drive_text(r: dict[str, Any]) -> str:
    d = r["drive"]
    scale = ""
    if r.get("odo_scale") is not None and r["odo_scale"] != 1.0:
        scale = f"scale {r['odo_scale']:.4f} (true {d['distance_scale']:.4f}), "
    return scale + (
        f"top {d['speed_max_mps']:g} m/s, wheels {d['left_wheel_error_pct']:+.2f}/"
        f"{d['right_wheel_error_pct']:+.2f} %, gyro {d['gyro_bias_deg_h']:+.1f} deg/h, "
        f"{d['route_m'] / 1000:.1f} km"
    )


def _matrix_line(r: dict[str, Any]) -> str:
    values = " ".join(f"{f(r):>{w}.{3 if h == 'SLAM/DR' else 2}f}" for h, w, f, _ in _COLUMNS[:-1])
    return f"{_cell(r):<18} {values} {r['scans_per_s_end_to_end']:>7.0f}  {_drive_text(r)}"


def print_matrix(rows: list[dict[str, Any]]) -> None:
    """One table: a line per cell, then the worst cell of each column."""
    if not rows:
        return
    print("\n" + f"{'cell':<18} " + " ".join(f"{h:>{w}}" for h, w, _, _ in _COLUMNS) + "  drive")
    for r in rows:
        print(_matrix_line(r))
    worst = []
    for header, _, value, high in _COLUMNS:
        pick = (max if high else min)(rows, key=value)
        worst.append(f"{header} {value(pick):.3g} ({_cell(pick)})")
    print("worst: " + "; ".join(worst), flush=True)


def cmd_table(args: argparse.Namespace, overrides: dict[str, Any]) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = json.loads(args.json_in.read_text())
    print_matrix(rows)
    return rows


def cmd_synth(args: argparse.Namespace, overrides: dict[str, Any]) -> list[dict[str, Any]]:
    """Generation time of a drive (no images) per world and lidar rate, in a fresh
    process each, written to a temporary folder."""
    duration = args.duration or args.accuracy_duration
    code = (
        "import json, sys, tempfile, time\n"
        "from slam_core.synth import SynthConfig, generate_drive\n"
        "with tempfile.TemporaryDirectory() as out:\n"
        "    cfg = SynthConfig(world=sys.argv[1], lidar_hz=float(sys.argv[2]))\n"
        "    t0 = time.perf_counter()\n"
        "    r = generate_drive(out, float(sys.argv[3]), int(sys.argv[4]), cfg)\n"
        "    r['wall_s'] = time.perf_counter() - t0\n"
        "print(json.dumps(r))\n"
    )
    rows = []
    for world in args.worlds:
        for hz in args.hz:
            proc = subprocess.run(
                [sys.executable, "-c", code, world, str(hz), str(duration), str(args.seeds[0])],
                cwd=ROOT, capture_output=True, text=True, check=True,
            )  # fmt: skip
            r = json.loads(proc.stdout.strip().splitlines()[-1])
            row = {"world": world, "hz": hz, "duration_s": duration, "wall_s": r["wall_s"],
                   "scans": r["counts"]["lidar_scans"], "stages_s": r["timing_s"]}  # fmt: skip
            print(f"{world:<10} {hz:>5g} Hz {duration:g} s: {row['scans']:>6} scans, "
                  f"{row['wall_s']:6.1f} s (lidar {r['timing_s'].get('lidar', 0):.1f} s)",
                  flush=True)  # fmt: skip
            rows.append(row)
    return rows


# Observation-model variants measured against dead reckoning (see bench/RESULTS.md).
PAPER = {
    "particles": 50,
    "resolution": 1.0,
    "offsets_k": 4,
    "yaw_offsets": 0,
    "correlation": "occupied",
    "offset_sigma": None,
    "yaw_sigma_deg": None,
    "move_to_best": True,
    "temperature": 1.0,
    "map_update_from": "best",
    "update_distance": 0.0,
    "update_yaw": 0.0,
    "min_points": 10,
}
VARIANTS: dict[str, dict[str, Any]] = {
    "paper (50 p, 1 m, 9x9, move to best)": PAPER,
    "paper, weights only (no move)": {**PAPER, "move_to_best": False},
    "defaults": {},
    "defaults, correlation=occupied": {"correlation": "occupied"},
    "defaults, no offset prior": {"offset_sigma": None, "yaw_sigma_deg": None},
    "defaults, no yaw search": {"yaw_offsets": 0},
    "defaults, yaw prior 0.03 deg": {"yaw_sigma_deg": 0.03},
    "defaults, map from best particle": {"map_update_from": "best"},
    "defaults, temperature 1": {"temperature": 1.0},
    "defaults, 1 m cells": {"resolution": 1.0},
    "defaults, 200 particles": {"particles": 200},
    "defaults, heading prior 0.2 deg / 25 m": {"heading_sigma_deg": 0.2, "heading_distance": 25.0},
}


def cmd_ablation(args: argparse.Namespace, overrides: dict[str, Any]) -> list[dict[str, Any]]:
    rows = []
    for name, variant in VARIANTS.items():
        if args.only and not any(o in name for o in args.only):
            continue
        ratios = []
        for seed in args.seeds:
            drive = ensure_drive(args.cache, args.accuracy_duration, seed)
            r = run_one(drive, {**variant, **overrides})
            r["variant"], r["seed"] = name, seed
            r["ratio"] = r["slam_rmse"] / r["dr_rmse"]
            ratios.append(r["ratio"])
            _print_row(f"  seed={seed}", r)
            rows.append(r)
        print(
            f"{name:<40} SLAM / DR per seed: " + ", ".join(f"{x:.3f}" for x in ratios), flush=True
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "what", choices=["speed", "sweep", "accuracy", "ablation", "synth", "table"]
    )
    parser.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "slam_bench")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument(
        "--duration", type=float, help="seconds (default: speed 1160, accuracy and synth 600)"
    )
    parser.add_argument("--sweep-duration", type=float, default=120.0)
    parser.add_argument("--accuracy-duration", type=float, default=600.0)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--worlds", nargs="+", default=list(MATRIX_WORLDS), choices=WORLDS)
    parser.add_argument("--hz", type=float, nargs="+", default=list(MATRIX_HZ))
    parser.add_argument(
        "--generator-defaults",
        action="store_true",
        help="accuracy: drives with the generator's default speeds, wheel and gyro errors "
        "(with --worlds city --hz 100: the drives of the accuracy figures before the matrix)",
    )
    parser.add_argument(
        "--gyro-bias-deg-h",
        type=float,
        help="speed: the drive's largest gyro bias (deg/h; default: the generator's)",
    )
    parser.add_argument("--only", nargs="+", help="ablation: variants whose name has one of these")
    parser.add_argument("--set", action="append", default=[], help="RunParams key=JSON value")
    parser.add_argument(
        "--json-out", "--json", dest="json_out", type=Path, help="also write the rows here"
    )
    parser.add_argument("--json-in", type=Path, help="table: the rows of an accuracy run")
    args = parser.parse_args(argv)
    overrides = {}
    for item in args.set:
        key, _, value = item.partition("=")
        overrides[key] = json.loads(value)
    args.cache.mkdir(parents=True, exist_ok=True)
    commands = {
        "speed": cmd_speed,
        "sweep": cmd_sweep,
        "accuracy": cmd_accuracy,
        "ablation": cmd_ablation,
        "synth": cmd_synth,
        "table": cmd_table,
    }
    rows = commands[args.what](args, overrides)
    if args.json_out:
        args.json_out.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
