"""The filter's time with other work beside it, on the core the filter leaves idle.

    .venv/bin/python bench/bench_contention.py --drive DRIVE [--drive ...] [--reps 2]

The filter runs on one core (its matcher is serial: process CPU equals wall time), so the
second core looks free for work of the back end or the products. This measures what such
work costs the filter: per drive and rep, the filter alone (``bench_loops.engine_of``, the
default parameters as the profile resolves them, no back end, no frames), then with a
thread beside it doing one kind of work until the filter ends:

- ``compute``: compiled arithmetic, GIL released, no memory traffic;
- ``memory``: compiled random reads from a 256 MB array, GIL released;
- ``mixed``: short compiled calls with small numpy steps between them (the back end's
  matcher does this);
- ``python``: pure Python, holding the GIL (the filter then waits for it at every return
  from a compiled kernel: Python's 5 ms switch interval);
- ``frames``: the run's own frames and video (``run_with_frames`` with the default
  schedule, slam.mp4 and preview.webp encoded as the frames come, ffmpeg in its own
  processes), in place of the thread.

Each kind runs between two runs alone and is set against their mean (the machine's speed
drifts within seconds); the medians over the reps close the report. The filter's own
thread's CPU time is set beside its wall time: where the CPU grows too, the two threads
share the hardware; where only the wall time grows, the filter waited (for the GIL).
``python`` is skipped unless ``--python`` (it slows the filter some fifty-fold).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from bench_loops import engine_of
from numba import njit

from slam_core.config import RunParams
from slam_core.frames import VideoStream
from slam_core.products import frames_ahead, run_with_frames


@njit(nogil=True, cache=True)
def _compute(n: int) -> float:
    s = 0.0
    for i in range(n):
        s += np.sin(i * 1e-3)
    return s


@njit(nogil=True, cache=True)
def _memory(a: np.ndarray, index: np.ndarray) -> float:
    s = 0.0
    for k in range(index.shape[0]):
        s += a[index[k]]
    return s


_BIG = np.random.default_rng(0).random(2**25)  # 256 MB
_INDEX = np.random.default_rng(1).integers(0, _BIG.shape[0], 2**20)


def _compute_loop(stop: threading.Event) -> None:
    while not stop.is_set():
        _compute(2_000_000)


def _memory_loop(stop: threading.Event) -> None:
    while not stop.is_set():
        _memory(_BIG, _INDEX)


def _mixed_loop(stop: threading.Event) -> None:
    a = np.zeros(64)
    while not stop.is_set():
        _compute(2000)
        a = a + 1.0
        a.sum()


def _python_loop(stop: threading.Event) -> None:
    x = 0
    while not stop.is_set():
        for i in range(10_000):
            x += i * i


BESIDE: dict[str, Callable[[threading.Event], None]] = {
    "compute": _compute_loop,
    "memory": _memory_loop,
    "mixed": _mixed_loop,
    "python": _python_loop,
}


def filter_beside(drive: Path, kind: str) -> tuple[float, float]:
    """Wall and CPU seconds (of the filter's own thread) of the filter over ``drive`` with
    work of ``kind`` beside it: where the thread's CPU grows with the wall time, the two
    share the hardware; where only the wall time grows, the filter waited (the GIL)."""
    engine = engine_of(drive, {})[0]
    if kind == "frames":
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp)
            every = RunParams().frame_every
            video = VideoStream(out / "slam.mp4", out / "preview.webp", frames_ahead(engine, every))
            began, cpu = time.perf_counter(), time.thread_time()
            run_with_frames(engine, None, out / "frames", every, video=video)
            seconds = time.perf_counter() - began, time.thread_time() - cpu
            video.close()
            return seconds
    stop = threading.Event()
    beside = None
    if kind != "alone":
        beside = threading.Thread(target=BESIDE[kind], args=(stop,), daemon=True)
        beside.start()
    began, cpu = time.perf_counter(), time.thread_time()
    engine.run()
    seconds = time.perf_counter() - began, time.thread_time() - cpu
    stop.set()
    if beside is not None:
        beside.join()
    return seconds


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--drive", type=Path, action="append", required=True)
    parser.add_argument("--reps", type=int, default=2)
    parser.add_argument("--python", action="store_true", help="also the pure-Python thread")
    args = parser.parse_args(argv)
    _compute(10)
    _memory(_BIG, _INDEX[:10])
    kinds = ["compute", "memory", "mixed", *(["python"] if args.python else []), "frames"]
    for drive in args.drive:
        engine_of(drive, {})[0].run(200)  # the kernels compiled and loaded before timing
        ratios: dict[str, list[tuple[float, float]]] = {kind: [] for kind in kinds}
        for rep in range(args.reps):
            # each kind between two runs alone, and set against their mean
            before = filter_beside(drive, "alone")
            parts = [f"alone {before[0]:.2f} s"]
            for kind in kinds:
                wall, cpu = filter_beside(drive, kind)
                after = filter_beside(drive, "alone")
                ratio = (wall / ((before[0] + after[0]) / 2), cpu / ((before[1] + after[1]) / 2))
                ratios[kind].append(ratio)
                parts.append(f"{kind} {wall:.2f} s ({ratio[0]:.2f}x, CPU {ratio[1]:.2f}x)")
                parts.append(f"alone {after[0]:.2f} s")
                before = after
            print(f"{drive.name} rep {rep}: {', '.join(parts)}", flush=True)
        medians = []
        for kind, rs in ratios.items():
            wall, cpu = np.median(np.array(rs), axis=0)
            medians.append(f"{kind} {wall:.2f}x (CPU {cpu:.2f}x)")
        print(f"{drive.name}: median over {args.reps} reps: {', '.join(medians)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
