"""Peak memory of the render stage of a job, in-process, on one drive.

    .venv/bin/python bench/bench_render_memory.py --drive DIR --job DIR --out DIR
        [--parts 47]

First (when ``--job`` has no ``result.pkl``) SLAM runs over the drive with the default
parameters and the texture is built in ``--parts`` parts, each written as the service's
``texture_part`` writes its checkpoint. Then the render stage as ``worker/stages.py``
does it: the parts merged in order into one builder, passed to ``finish_run`` with no
other reference. Prints the traced (``tracemalloc``) peak of each step of the render,
the process's resident memory before it and its peak (VmHWM) after, and the SHA-256 of
every artefact but the summary (compare runs of two versions: they must match).
"""

from __future__ import annotations

import argparse
import hashlib
import pickle
import shutil
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

import slam_core.artifacts as artifacts
import slam_core.products as products
from slam_core.backend import final_result
from slam_core.config import RunParams
from slam_core.engine import SlamEngine
from slam_core.io.dataset import Dataset, open_dataset
from slam_core.motion import odometry_of
from slam_core.pipeline import prepare_inputs
from slam_core.profiles import resolve as resolve_profile
from slam_core.texture_stage import TextureBuilder

STEPS: list[tuple[str, int, int]] = []  # (step, traced MB at entry, traced peak MB)


def _status_mb(key: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key):
            return int(line.split()[1]) // 1024
    return -1


def _traced(module: Any, name: str) -> None:
    """Record the traced peak of every call of ``module.name``."""
    fn: Callable[..., Any] = getattr(module, name)

    def inner(*args: Any, **kwargs: Any) -> Any:
        entry = tracemalloc.get_traced_memory()[0]
        tracemalloc.reset_peak()
        out = fn(*args, **kwargs)
        STEPS.append(
            (f"{module.__name__}.{name}", entry >> 20, tracemalloc.get_traced_memory()[1] >> 20)
        )
        return out

    setattr(module, name, inner)


def _builder(dataset: Dataset, result: Any, params: RunParams) -> TextureBuilder:
    builder = products.new_texture_builder(dataset, result[0], params.texture)
    assert builder is not None, "the drive has no stereo pairs"
    return builder


def prepare(dataset: Dataset, job: Path, parts: int) -> None:
    params = RunParams(frame_every=0)
    odometry = odometry_of(dataset)
    inputs = prepare_inputs(dataset, params, odometry)
    params, _ = resolve_profile(params, inputs)
    engine = SlamEngine(inputs, params)
    engine.run(None)
    result = final_result(engine, params)
    job.mkdir(parents=True, exist_ok=True)
    with (job / "result.pkl").open("wb") as fh:
        pickle.dump((result, params, odometry), fh)
    first_builder = _builder(dataset, result, params)
    rectify, view = first_builder.resolve_rectify(), first_builder.view()
    for part in range(parts):
        builder = _builder(dataset, result, params)
        builder.rectify = rectify
        builder.use_view(view)
        first = part * builder.total // parts
        builder.done = first
        builder.run((part + 1) * builder.total // parts - first)
        np.savez(job / f"texture-part-{part:05d}.npz", **builder.state_dict())  # type: ignore[arg-type]


def render(dataset: Dataset, job: Path, out: Path) -> None:
    with (job / "result.pkl").open("rb") as fh:
        result, params, odometry = pickle.load(fh)

    def merged() -> TextureBuilder:  # as worker/stages.py::_merged_texture
        builder = _builder(dataset, result, params)
        for path in sorted(job.glob("texture-part-*.npz")):
            piece = _builder(dataset, result, params)
            with np.load(path) as state:
                piece.load_state_dict(dict(state))
            builder.merge(piece)
        STEPS.append(("merge parts", 0, tracemalloc.get_traced_memory()[1] >> 20))
        tex = builder.texture
        print(f"texture: {len(tex.counts)} tiles, {tex.cells_covered()} cells covered")
        return builder

    for module, name in [(products, "texture_metrics"), (products, "write_texture"),
                         (artifacts, "map_image"), (artifacts, "write_points")]:  # fmt: skip
        _traced(module, name)
    shutil.rmtree(out, ignore_errors=True)
    print(f"before render: VmRSS {_status_mb('VmRSS')} MB, VmHWM {_status_mb('VmHWM')} MB")
    began = time.perf_counter()
    tracemalloc.start()
    products.finish_run(out, result, dataset, params, {}, odometry, None, merged())
    tracemalloc.stop()
    print(f"render {time.perf_counter() - began:.1f} s (traced)")
    for step, entry, peak in STEPS:
        print(f"  {step:36s} traced at entry {entry:5d} MB, peak {peak:5d} MB")
    print(f"peak resident memory (VmHWM): {_status_mb('VmHWM')} MB")
    for path in sorted(out.iterdir()):
        if path.is_file() and path.name != "summary.json":
            print(hashlib.sha256(path.read_bytes()).hexdigest()[:16], path.name)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drive", type=Path, required=True)
    ap.add_argument("--job", type=Path, required=True, help="SLAM result and texture parts")
    ap.add_argument("--out", type=Path, required=True, help="artefacts (replaced)")
    ap.add_argument("--parts", type=int, default=47)
    args = ap.parse_args()
    dataset = open_dataset(args.drive)
    if not (args.job / "result.pkl").is_file():
        prepare(dataset, args.job, args.parts)
        print(f"prepared {args.job}; run again for a render in a fresh process")
        return
    render(dataset, args.job, args.out)


if __name__ == "__main__":
    main()
