"""Foundation benchmark: generation time of a 10-minute drive, load time and peak memory of
a full-length (1160 s) drive.

    .venv/bin/python bench/bench_foundation.py [--workdir bench/_data]

Each measurement runs in a fresh subprocess so its peak RSS is its own.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

LOAD = """
import json, resource, sys, time
t0 = time.perf_counter()
from slam_core.io.dataset import open_dataset
from slam_core.motion import odometry_of
t1 = time.perf_counter()
ds = open_dataset(sys.argv[1])
t2 = time.perf_counter()
odo = odometry_of(ds)
t3 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "load_s": t2 - t1, "dead_reckoning_s": t3 - t2,
    "scans": int(ds.lidar_t.shape[0]), "beams": ds.n_beams, "fog_rows": int(ds.fog_t.shape[0]),
    "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""

GEN = """
import json, resource, sys, time
from pathlib import Path
from slam_core.synth import generate_drive
t0 = time.perf_counter()
generate_drive(Path(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3]))
print(json.dumps({"generate_s": time.perf_counter() - t0,
    "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def _run(code: str, *args: str) -> dict[str, float]:
    out = subprocess.run(
        [sys.executable, "-c", code, *args], check=True, capture_output=True, text=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--workdir", default="bench/_data")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    work = Path(args.workdir)
    work.mkdir(parents=True, exist_ok=True)

    ten = work / "drive_600s"
    full = work / "drive_1160s"
    import shutil

    for d in (ten, full):
        shutil.rmtree(d, ignore_errors=True)
    # Warm the numba cache first so the timing is the generator's, not the compiler's.
    _run(GEN, str(work / "warm"), "5", str(args.seed))
    shutil.rmtree(work / "warm", ignore_errors=True)
    gen10 = _run(GEN, str(ten), "600", str(args.seed))
    print(
        f"generate 600 s drive:  {gen10['generate_s']:.1f} s  "
        f"(peak RSS {gen10['peak_rss_mb']:.0f} MB; target < 120 s)"
    )
    gen_full = _run(GEN, str(full), "1160", str(args.seed))
    print(
        f"generate 1160 s drive: {gen_full['generate_s']:.1f} s  "
        f"(peak RSS {gen_full['peak_rss_mb']:.0f} MB)"
    )
    size = sum(p.stat().st_size for p in full.rglob("*") if p.is_file()) / 1e6
    t = time.perf_counter()
    load = _run(LOAD, str(full))
    wall = time.perf_counter() - t
    print(
        f"load 1160 s drive:     {load['load_s']:.2f} s for {load['scans']} scans x "
        f"{load['beams']} beams, {load['fog_rows']} gyro rows, {size:.0f} MB on disk "
        f"(target < 10 s)"
    )
    print(f"dead reckoning:        {load['dead_reckoning_s']:.2f} s")
    print(
        f"peak memory (load):    {load['peak_rss_mb']:.0f} MB (target < 1024 MB); "
        f"process wall {wall:.1f} s incl. imports {load['import_s']:.2f} s"
    )


if __name__ == "__main__":
    main()
