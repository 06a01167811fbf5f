"""Where the back end's CPU goes: each part's own thread CPU on a saved filter state.

    .venv/bin/python bench/bench_backend_cpu.py --states /tmp/s12/matrix --world city \
        --hz 20 --seed 1

Runs ``bench_loops.py backend`` on one cell with the back end's parts wrapped: each call's
``time.thread_time()`` (the calling thread's CPU, so time spent waiting for another thread,
the GIL or another process does not count, as it does in wall time on a shared machine),
summed over the threads. Prints the parts, their calls and the process's CPU. The parts
overlap (``lidar_scale._icp`` is inside the lidar scale), so the rows do not add up.
"""

from __future__ import annotations

import argparse
import collections
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_loops  # noqa: E402

from slam_core import lidar_scale, match_pruned, posegraph_loops, posegraph_match  # noqa: E402

PARTS: list[tuple[ModuleType, str]] = [
    (lidar_scale, "cloud_around"),
    (lidar_scale, "line_normals"),
    (lidar_scale, "_icp"),
    (posegraph_loops, "build_grid"),
    (posegraph_loops, "field_of"),
    (posegraph_loops, "_query_cloud"),
    (posegraph_loops, "match"),
    (posegraph_loops, "check_bias"),
    (posegraph_loops, "_solve_annealed"),
    (posegraph_match, "correlate_coarse"),
    (match_pruned, "dilate"),
]


def wrap(module: ModuleType, name: str, cpu: dict[str, float], calls: dict[str, int]) -> None:
    """Replace ``module.name`` by a wrapper adding each call's thread CPU to ``cpu``."""
    inner: Callable[..., Any] = getattr(module, name)
    label = f"{module.__name__.rsplit('.', 1)[-1]}.{name}"
    lock = threading.Lock()

    def timed(*args: Any, **kwargs: Any) -> Any:
        began = time.thread_time()
        try:
            return inner(*args, **kwargs)
        finally:
            spent = time.thread_time() - began
            with lock:
                cpu[label] += spent
                calls[label] += 1

    setattr(module, name, timed)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=Path, required=True, help="bench_loops.py's states")
    parser.add_argument("--cache", type=Path, help="its drives (bench_loops.py --cache)")
    parser.add_argument("--world", default="city")
    parser.add_argument("--hz", default="20")
    parser.add_argument("--seed", default="1")
    args = parser.parse_args(argv)
    cpu: dict[str, float] = collections.defaultdict(float)
    calls: dict[str, int] = collections.defaultdict(int)
    for module, name in PARTS:
        wrap(module, name, cpu, calls)
    cell = ["--worlds", args.world, "--hz", args.hz, "--seeds", args.seed]
    cache = ["--cache", str(args.cache)] if args.cache else []
    began = time.process_time()
    bench_loops.main(["backend", "--states", str(args.states), *cache, *cell])
    total = time.process_time() - began
    for label in sorted(cpu, key=lambda k: -cpu[k]):
        print(f"{label:34s} {cpu[label]:7.2f} s CPU  {calls[label]:6d} calls")
    print(f"process CPU (loading the drive and the state included) {total:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
