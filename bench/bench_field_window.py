"""``likelihood.field_window`` before and after session 6, on the windows of real runs.

    PYTHONPATH=. .venv/bin/python bench/bench_field_window.py DATASET \\
        [--set correlation='"field"'] [--set max_scans=3000]

Runs ``run_slam`` on DATASET (a drive folder or a CARMEN log; ``--set`` RunParams fields as
JSON, e.g. ``correlation`` "field" for a car drive). Every window the run asks for (the
filter's per correlation update, the back end's per submap) is computed by the session-5
version (the distance repaired on the whole window, kept below as the reference) and by
today's (repaired only on the cells within the cutoff plus one), in alternating order, and
compared bit for bit. Prints the number of windows, their cells, the share within the
cutoff, the seconds of each version and of OpenCV's distance transform alone, and how
many windows differ (must be 0).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from slam_core import likelihood
from slam_core.config import RunParams
from slam_core.pipeline import run_slam

CURRENT = likelihood.field_window


def session5_field_window(
    grid_arrays: tuple[int, np.ndarray, int, int, np.ndarray],
    bounds: tuple[int, int, int, int],
    resolution: float,
    sigma: float,
) -> likelihood.FieldWindow:
    """The field as session 5 computed it: the square-root repair on every cell."""
    shift, table, ty0, tx0, pool = grid_arrays
    ix0, iy0, ix1, iy1 = bounds
    mask = np.empty((max(iy1 - iy0, 1), max(ix1 - ix0, 1)), dtype=np.uint8)
    if likelihood.occupied_window(shift, table, ty0, tx0, pool, ix0, iy0, mask) == 0:
        return likelihood.FieldWindow(np.zeros(mask.shape, dtype=np.float32), ix0, iy0)
    dist = cv2.distanceTransform(mask, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    dist = np.sqrt(np.rint(np.square(dist, dtype=np.float64))).astype(np.float32)
    scale = np.float32(-0.5 * (resolution / sigma) ** 2)
    near = dist < np.float32(4.0 * sigma / resolution)
    field = np.zeros(mask.shape, dtype=np.float32)
    d = dist[near]
    field[near] = np.exp(scale * d * d)
    return likelihood.FieldWindow(field, ix0, iy0)


class Recorder:
    """Stands in for ``likelihood.field_window``: times both versions on each call."""

    def __init__(self) -> None:
        self.calls = 0
        self.cells = 0
        self.near = 0
        self.differ = 0
        self.seconds = {"session 5": 0.0, "today": 0.0, "distance transform": 0.0}

    def __call__(self, *args: Any) -> likelihood.FieldWindow:
        versions = [("session 5", session5_field_window), ("today", CURRENT)]
        out = {}
        for name, fn in versions if self.calls % 2 == 0 else versions[::-1]:
            t0 = time.perf_counter()
            out[name] = fn(*args)
            self.seconds[name] += time.perf_counter() - t0
        self._time_transform(*args)
        a, b = out["session 5"], out["today"]
        self.calls += 1
        self.cells += a.field.size
        self.near += int(np.count_nonzero(a.field))
        self.differ += not (a.field.tobytes() == b.field.tobytes() and a.ix0 == b.ix0)
        return b

    def _time_transform(self, grid_arrays: Any, bounds: Any, *_: Any) -> None:
        ix0, iy0, ix1, iy1 = bounds
        mask = np.empty((max(iy1 - iy0, 1), max(ix1 - ix0, 1)), dtype=np.uint8)
        likelihood.occupied_window(*grid_arrays, ix0, iy0, mask)
        t0 = time.perf_counter()
        cv2.distanceTransform(mask, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        self.seconds["distance transform"] += time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--set", action="append", default=[], help="RunParams key=JSON value")
    args = parser.parse_args(argv)
    overrides = {k: json.loads(v) for k, v in (item.split("=", 1) for item in args.set)}
    params = RunParams(**{"frame_every": 0, "video": False, **overrides})
    rec = Recorder()
    likelihood.field_window = rec  # the engine and the back end call it through the module
    with tempfile.TemporaryDirectory() as out:
        summary = run_slam(args.dataset, out, params, progress=False)
    print(
        f"{args.dataset.name} {json.dumps(overrides)}: {summary['scans_processed']} scans, "
        f"{rec.calls} windows, {rec.cells / max(rec.calls, 1) / 1e6:.2f} M cells each, "
        f"{100 * rec.near / max(rec.cells, 1):.1f} % within the cutoff; seconds: "
        + ", ".join(f"{k} {v:.2f}" for k, v in rec.seconds.items())
        + f"; windows that differ: {rec.differ}",
        flush=True,
    )
    return 1 if rec.differ else 0


if __name__ == "__main__":
    raise SystemExit(main())
