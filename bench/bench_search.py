"""The matcher's search, exhaustive against branch and bound, on the same drives in one run.

    .venv/bin/python bench/bench_search.py --worlds city grid --hz 20 --duration 300
    .venv/bin/python bench/bench_search.py --drive /tmp/d --reference-seconds 60

Every drive is run end to end through ``run_slam`` (default parameters plus ``--set``)
once per ``search`` setting, each in its own process, the settings alternating so load
drifts hit both. Printed per run: scans/s end to end and of the filter alone, the
correlation's seconds, map cells read by the matcher (``search.correlate`` returns them;
the exhaustive kernel reads ``points x ((2k+1)^2 + 9 (Y-1))`` per particle) and cells
read per second, peak memory, and a hash of the trajectory and of the map: the two
settings must give the same bytes. ``--reference-seconds`` also times the paper's method
in plain numpy (``bench/paper_reference.py``) on the first seconds of the first drive,
in the same run, as the ratio anchor. Drives come from ``bench_slam.py``'s cache
(``matrix_config``: the accuracy matrix's worlds and seed settings).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

from bench_slam import ensure_drive, matrix_config
from child import run_json_child

ROOT = Path(__file__).resolve().parents[1]

# Runs in a fresh process: run_slam with a counter around the matcher the engine calls.
CHILD = """
import hashlib, json, resource, sys, tempfile, time
from pathlib import Path
import numpy as np
from slam_core import kernels, search
from slam_core.config import RunParams
from slam_core.pipeline import run_slam

params = RunParams(**json.loads(sys.argv[2]))
reads = [0]
exhaustive, multires = kernels.correlate, search.correlate

def count_exhaustive(*a):
    points, yaws, k, support = a[1], a[2], a[3], a[11]
    reads[0] += int(support[: points.shape[0]].sum()) * a[0].shape[0] * (
        (2 * k + 1) ** 2 + 9 * (yaws.shape[0] - 1))
    return exhaustive(*a)

def count_multires(*a):
    reads[0] += multires(*a)

kernels.correlate, search.correlate = count_exhaustive, count_multires
with tempfile.TemporaryDirectory() as out:
    t0, c0 = time.perf_counter(), time.process_time()
    s = run_slam(sys.argv[1], out, params, progress=False)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    digest = hashlib.sha256()
    for name in ("trajectory.tum", "occupancy.npy"):
        digest.update((Path(out) / name).read_bytes())
stages = s["timings_s"]["engine_stages"]
print(json.dumps({
    "search": params.search, "scans": s["scans_processed"], "wall_s": wall, "cpu_s": cpu,
    "engine_s": s["timings_s"]["engine"], "correlation_s": stages["correlation"],
    "updates": s["filter"]["updates"], "cells_read": reads[0],
    "aligned_m": (s.get("trajectory_error") or {}).get("slam", {}).get("aligned", {}).get("rmse"),
    "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    "sha256": digest.hexdigest()[:16], "particles": params.particles,
    "timings": {k: v for k, v in s["timings_s"].items() if isinstance(v, float)},
}))
"""


def run_child(drive: Path, params: dict[str, Any]) -> dict[str, Any]:
    env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    return run_json_child(
        CHILD, [str(drive), json.dumps(params)], f"run on {drive} failed", env=env
    )


def load() -> str:
    return Path("/proc/loadavg").read_text().split()[0]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--drive", type=Path, nargs="*", default=[], help="dataset folders")
    parser.add_argument("--worlds", nargs="*", default=[], help="matrix worlds to generate")
    parser.add_argument("--hz", type=float, default=20.0)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--duration", type=float, default=300.0)
    parser.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "slam_bench")
    parser.add_argument("--searches", nargs="+", default=["exhaustive", "multires"])
    parser.add_argument("--set", action="append", default=[], help="RunParams key=JSON value")
    parser.add_argument("--reference-seconds", type=float, default=0.0)
    parser.add_argument("--json-out", type=Path)
    args = parser.parse_args(argv)
    overrides = {k: json.loads(v) for k, v in (item.split("=", 1) for item in args.set)}
    drives = list(args.drive) + [
        ensure_drive(args.cache, args.duration, args.seed, matrix_config(w, args.hz, args.seed))
        for w in args.worlds
    ]
    rows: list[dict[str, Any]] = []
    for i, drive in enumerate(drives):
        order = args.searches if i % 2 == 0 else args.searches[::-1]
        for how in order:
            r = {"drive": drive.name, "load": load()}
            r.update(run_child(drive, {**overrides, "search": how}))
            rows.append(r)
            print(
                f"{drive.name} {how:10s} load {r['load']}: {r['scans'] / r['wall_s']:7.1f} scans/s "
                f"end to end, filter {r['scans'] / r['engine_s']:7.1f} scans/s "
                f"({r['scans'] * r['particles'] / r['engine_s']:,.0f} particle-scans/s), "
                f"correlation {r['correlation_s']:.1f} s, {r['cells_read'] / 1e9:.2f} G cells read "
                f"({r['cells_read'] / max(r['correlation_s'], 1e-9) / 1e6:,.0f} M/s), "
                f"{r['updates']} updates, aligned {r['aligned_m']}, peak {r['peak_mb']:.0f} MB, "
                f"sha {r['sha256']}",
                flush=True,
            )
            parts = {"wall": r["wall_s"], **r["timings"]}
            print("  seconds: " + ", ".join(f"{k} {v:.2f}" for k, v in parts.items()), flush=True)
        same = {r["sha256"] for r in rows if r["drive"] == drive.name}
        print(f"{drive.name}: {'identical' if len(same) == 1 else 'DIFFERENT'} results", flush=True)
    if args.reference_seconds > 0 and drives:
        sys.path.insert(0, str(ROOT / "bench"))
        from paper_reference import anchor_line, ratios, run_anchors

        from slam_core.io.dataset import open_dataset

        refs = run_anchors(open_dataset(drives[0]), args.reference_seconds)
        rows.append({"reference": refs, "load": load()})
        print(
            f"paper method on the first {args.reference_seconds:g} s of {drives[0].name} "
            f"(load {load()}): {anchor_line(refs)}",
            flush=True,
        )
        for r in rows[:-1]:
            filt = ratios(r["scans"] * r["particles"] / r["engine_s"], refs)
            e2e = ratios(r["scans"] * r["particles"] / r["wall_s"], refs)
            print(f"  {r['drive']} {r['search']}: filter {filt}; end to end {e2e} the paper method")
    if args.json_out:
        args.json_out.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
