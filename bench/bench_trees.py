"""Two or more code trees on the same drives, end to end, alternating, in one run.

    .venv/bin/python bench/bench_trees.py --tree main=/tmp/main-copy --tree new=. \\
        --drive /tmp/slam_bench/drive_A --drive /tmp/slam_bench/drive_B --reps 2 \\
        --reference-seconds 60 --json-out /tmp/trees.json

Each run is ``run_slam`` with default parameters in a fresh process whose working
directory and ``PYTHONPATH`` are the tree (``bench_search.CHILD``: wall time, the filter's
time, the stage timings of ``summary.json``, a hash of the trajectory and the map). The
trees take turns in a rotating order, so a change of load hits each alike; the load
average is printed beside each run. A tree's first run compiles its numba kernels (the
cache lives beside the sources): warm each tree once before timing it. With
``--reference-seconds`` the paper's method in plain numpy (``paper_reference.py``, written
both ways: the paper's loops and the vectorized rewrite) is timed last on the first seconds
of the first drive, as the ratio anchors; with ``--bracket`` it is timed before the first
drive and after each drive's runs instead, and each run is set against the mean of the two
timings around it (the machine's speed drifts within a run of many minutes).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

from bench_search import CHILD
from child import run_json_child
from paper_reference import anchor_line, ratios, run_anchors


def run_tree(tree: Path, drive: Path) -> dict[str, Any]:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    return run_json_child(
        CHILD, [str(drive), json.dumps({})], f"{tree} on {drive} failed", cwd=tree, env=env
    )


def load() -> str:
    return Path("/proc/loadavg").read_text().split()[0]


def print_run(r: dict[str, Any]) -> None:
    parts = ", ".join(f"{key} {v:.2f}" for key, v in r["timings"].items())
    print(
        f"{r['drive']} rep {r['rep']} {r['tree']} load {r['load']}: wall {r['wall_s']:.2f} s "
        f"({r['scans'] / r['wall_s']:.0f} scans/s), filter {r['engine_s']:.2f} s "
        f"({r['scans'] / r['engine_s']:.0f} scans/s), not filter "
        f"{r['wall_s'] - r['engine_s']:.2f} s: {parts}; CPU {r['cpu_s']:.2f} s "
        f"(all threads: less moved by other load than wall time); sha {r['sha256']}",
        flush=True,
    )


def time_anchor(dataset: Any, seconds: float) -> dict[str, Any]:
    """Both forms of the paper's method timed now on the first ``seconds`` of ``dataset``."""
    before = load()
    refs = run_anchors(dataset, seconds)
    print(f"paper method (load {before}): {anchor_line(refs)}", flush=True)
    return {"reference": refs, "load": before}


def bracketed(before: dict[str, Any], after: dict[str, Any]) -> dict[str, Any]:
    """The anchors timed just before and just after a group of runs, as one: each style's
    mean rate (the runs met the machine as it was between the two)."""
    out = {}
    for st, a in before.items():
        b = after[st]
        rate = (a["particle_scans_per_second"] + b["particle_scans_per_second"]) / 2
        out[st] = {"style": st, "particle_scans_per_second": rate}
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--tree", action="append", required=True, help="NAME=DIR")
    parser.add_argument("--drive", type=Path, action="append", required=True)
    parser.add_argument("--reps", type=int, default=2)
    parser.add_argument("--reference-seconds", type=float, default=0.0)
    parser.add_argument(
        "--bracket",
        action="store_true",
        help="time the reference before the first drive and after each drive's runs; each "
        "run's ratio is against the two around it",
    )
    parser.add_argument("--json-out", type=Path)
    args = parser.parse_args(argv)
    trees = [(n, Path(d).resolve()) for n, d in (t.split("=", 1) for t in args.tree)]
    anchor: Callable[[], dict[str, Any]] | None = None
    if args.reference_seconds > 0:
        sys.path.insert(0, str(trees[0][1]))
        # Imported here, from the first tree: the reference reads the drive as that tree does.
        from slam_core.io.dataset import open_dataset

        anchor = partial(time_anchor, open_dataset(args.drive[0]), args.reference_seconds)
    bracket = args.bracket and anchor is not None
    rows: list[dict[str, Any]] = []
    anchors: list[dict[str, Any]] = []
    groups: list[int] = []  # per run: the index of the anchor timed just before its drive
    if anchor is not None and bracket:
        anchors.append(anchor())
    for rep in range(args.reps):
        for i, drive in enumerate(args.drive):
            k = (rep + i) % len(trees)
            for name, tree in trees[k:] + trees[:k]:
                r = {"tree": name, "drive": drive.name, "rep": rep, "load": load()}
                r.update(run_tree(tree, drive))
                rows.append(r)
                groups.append(len(anchors) - 1)
                print_run(r)
            if anchor is not None and bracket:
                anchors.append(anchor())
    if anchor is not None and not bracket:
        anchors.append(anchor())
    lowest: dict[str, float] = {}
    for r, g in zip(rows, groups, strict=True):
        if not anchors:
            break
        refs = (
            bracketed(anchors[g]["reference"], anchors[g + 1]["reference"])
            if bracket
            else anchors[-1]["reference"]
        )
        rate = r["scans"] * r["particles"] / r["wall_s"]
        e2e = ratios(rate, refs)
        filt = ratios(r["scans"] * r["particles"] / r["engine_s"], refs)
        r["anchor_particle_scans_per_second"] = {
            st: a["particle_scans_per_second"] for st, a in refs.items()
        }
        print(f"  {r['drive']} rep {r['rep']} {r['tree']}: end to end {e2e}; filter {filt}")
        loops = rate / refs["loops"]["particle_scans_per_second"]
        lowest[r["tree"]] = min(lowest.get(r["tree"], math.inf), loops)
    for name, value in lowest.items():
        print(f"{name}: lowest end to end {value:.0f}x the paper's loops")
    if args.json_out:
        args.json_out.write_text(json.dumps([*rows, *anchors], indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
