"""Benchmark of the SLAM engine on generated drives: speed, memory, scaling, accuracy.

    .venv/bin/python bench/bench_slam.py speed     # full-length drive, 100 particles, 0.2 m
    .venv/bin/python bench/bench_slam.py sweep     # particles 25..200, resolution 1..0.1 m
    .venv/bin/python bench/bench_slam.py accuracy  # 3 seeds x 10 min: SLAM vs dead reckoning
    .venv/bin/python bench/bench_slam.py ablation --accuracy-duration 300  # model variants

Every configuration runs end to end (open dataset, odometry, engine, artefacts) in its own
process, so its peak memory (ru_maxrss) is its own. Drives are generated once into
``--cache`` and reused. Options ``--set key=value`` override RunParams fields (JSON values).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def generator_fingerprint() -> str:
    """Short hash of the generator's source: a cached drive is reused only while the code
    that made it is unchanged (a stale cache once gave figures on outdated drives)."""
    import hashlib

    h = hashlib.sha256()
    for src in sorted((ROOT / "slam_core" / "synth").glob("*.py")):
        h.update(src.read_bytes())
    return h.hexdigest()[:10]


def ensure_drive(cache: Path, duration_s: float, seed: int) -> Path:
    """A generated drive of ``duration_s`` seconds (made once per generator version, then
    reused)."""
    from slam_core.synth import generate_drive

    path = cache / f"drive_{int(duration_s)}s_seed{seed}_{generator_fingerprint()}"
    if not (path / "ground_truth.tum").is_file():
        t0 = time.perf_counter()
        generate_drive(path, duration_s, seed)
        print(f"generated {path} in {time.perf_counter() - t0:.1f} s", flush=True)
    return path


def run_one(dataset: Path, overrides: dict[str, Any]) -> dict[str, Any]:
    """Run ``run_slam`` in a fresh process; returns the figures of its summary."""
    code = (
        "import json, sys, tempfile\n"
        "from slam_core.config import RunParams\n"
        "from slam_core.pipeline import run_slam\n"
        "params = RunParams(**json.loads(sys.argv[2]))\n"
        "with tempfile.TemporaryDirectory() as out:\n"
        "    s = run_slam(sys.argv[1], out, params, progress=False)\n"
        "print(json.dumps(s))\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, str(dataset), json.dumps(overrides)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=False,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"run failed ({overrides}):\n{proc.stderr[-3000:]}")
    s = json.loads(proc.stdout.strip().splitlines()[-1])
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
        "slam_rmse": te.get("slam", {}).get("aligned", {}).get("rmse"),
        "dr_rmse": te.get("dead_reckoning", {}).get("aligned", {}).get("rmse"),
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
    drive = ensure_drive(args.cache, args.duration, args.seed)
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


def cmd_accuracy(args: argparse.Namespace, overrides: dict[str, Any]) -> list[dict[str, Any]]:
    rows = []
    for seed in args.seeds:
        drive = ensure_drive(args.cache, args.accuracy_duration, seed)
        r = run_one(drive, dict(overrides))
        r["seed"] = seed
        r["ratio"] = r["slam_rmse"] / r["dr_rmse"]
        _print_row(f"seed={seed}", r)
        print(f"{'':<22} SLAM / dead reckoning = {r['ratio']:.3f}", flush=True)
        rows.append(r)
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
    parser.add_argument("what", choices=["speed", "sweep", "accuracy", "ablation"])
    parser.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "slam_bench")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--duration", type=float, default=1160.0)
    parser.add_argument("--sweep-duration", type=float, default=120.0)
    parser.add_argument("--accuracy-duration", type=float, default=600.0)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--only", nargs="+", help="ablation: variants whose name has one of these")
    parser.add_argument("--set", action="append", default=[], help="RunParams key=JSON value")
    parser.add_argument("--json", type=Path, help="also write the rows to this file")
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
    }
    rows = commands[args.what](args, overrides)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
