"""Loop closure on the accuracy matrix, the back end alone on saved filter states.

The back end is a pure function of the engine's final state (slam_core/backend.py), so
the filter runs once per cell and its state is saved; back-end variants then run on it in
seconds instead of the whole run's minute:

    .venv/bin/python bench/bench_loops.py state                  # run and save the filters
    .venv/bin/python bench/bench_loops.py backend --json-out F   # loop closure on each
    .venv/bin/python bench/bench_loops.py backend --bp fine_search=1.2 --bp map_model.free_stop=0

``--bp key=JSON`` overrides a ``BackendParams`` field (``map_model.X``, ``lidar.X`` or
``bias.X`` a field of that nested one). Cells: ``--worlds``, ``--hz``, ``--seeds`` as
bench_slam.py accuracy, on its cached drives (``--cache``; a missing drive is generated).
Each row: the filter's, the back end's and dead reckoning's ATE (aligned and raw, m, every
scan), the loops' counts, and the kept loops' error against the truth (the true relative
pose of their keyframes).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_slam import MATRIX_HZ, MATRIX_WORLDS, drive_truth, ensure_drive, matrix_config

from slam_core import se2
from slam_core.backend import backend_params, calibration_stats, correct
from slam_core.config import RunParams
from slam_core.engine import SlamEngine
from slam_core.io.dataset import open_dataset
from slam_core.metrics import trajectory_error
from slam_core.motion import odometry_of
from slam_core.pipeline import prepare_inputs
from slam_core.posegraph_loops import BackendParams, across_street
from slam_core.profiles import resolve
from slam_core.synth import SynthConfig
from slam_core.trajectory import Trajectory


def cell_drive(args: argparse.Namespace, world: str, hz: float, seed: int) -> Path:
    config = matrix_config(world, float(hz), seed)
    return ensure_drive(
        args.cache, args.duration, seed, None if config == SynthConfig() else config
    )


def engine_of(drive: Path, overrides: dict[str, Any]) -> tuple[SlamEngine, RunParams, Any]:
    """The cell's engine; its filter is the run's without the back end (``loop_closure``
    off, so a state saved before a profile turned it on still restores)."""
    dataset = open_dataset(drive)
    params = RunParams(frame_every=0, video=False, **{"loop_closure": False, **overrides})
    inputs = prepare_inputs(dataset, params, odometry_of(dataset))
    params, _ = resolve(params, inputs)
    return SlamEngine(inputs, params), params, dataset


def state_path(args: argparse.Namespace, drive: Path) -> Path:
    """The saved filter of a drive; with ``--set`` overrides, one per set of them."""
    if not args.run_overrides:
        return args.states / f"{drive.name}.npz"
    key = json.dumps(args.run_overrides, sort_keys=True).encode()
    return args.states / f"{drive.name}_{hashlib.sha256(key).hexdigest()[:8]}.npz"


def cmd_state(args: argparse.Namespace, cells: list[tuple[str, float, int]]) -> None:
    args.states.mkdir(parents=True, exist_ok=True)
    for world, hz, seed in cells:
        drive = cell_drive(args, world, hz, seed)
        out = state_path(args, drive)
        if out.is_file():
            continue
        t0 = time.perf_counter()
        engine, _, _ = engine_of(drive, args.run_overrides)
        engine.run()
        engine.save_state(out)
        print(f"{world} {hz:g} Hz s{seed}: filter {time.perf_counter() - t0:.1f} s", flush=True)


def with_overrides(bp: BackendParams, items: list[str]) -> BackendParams:
    for item in items:
        key, _, value = item.partition("=")
        v = json.loads(value)
        if key.startswith(("map_model.", "lidar.", "bias.")):  # a nested dataclass's field
            part, _, sub = key.partition(".")
            value = tuple(v) if isinstance(v, list) else v
            nested = dataclasses.replace(getattr(bp, part), **{sub: value})
            bp = dataclasses.replace(bp, **{part: nested})
        else:
            bp = dataclasses.replace(bp, **{key: tuple(v) if isinstance(v, list) else v})
    return bp


def loop_errors(c: Any, t_ns: np.ndarray, truth: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """(L,) position error (m) and (L,) absolute yaw error (deg) of each kept loop against
    the truth's relative pose; of an along-only loop, the error across the street."""
    loops = c.graph.loops
    if not loops:
        return np.zeros(0), np.zeros(0)
    gt = truth.interpolate(t_ns[c.key])
    j = np.array([lp.j for lp in loops])
    i = np.array([lp.i for lp in loops])
    z = np.array([lp.z for lp in loops])
    true = se2.between(gt[j], gt[i])
    yaw = np.degrees(np.abs(se2.wrap(z[:, 2] - true[:, 2])))
    e = z[:, :2] - true[:, :2]
    err = np.hypot(*e.T)
    for k, lp in enumerate(loops):
        if lp.along_only:
            err[k] = abs(across_street(lp.z, e[k]))
    return err, yaw


def ate(poses: np.ndarray, t_ns: np.ndarray, truth: Trajectory) -> tuple[float, float]:
    e = trajectory_error(Trajectory(t_ns, poses), truth)
    return e["aligned"]["rmse"], e["raw"]["rmse"]  # type: ignore[index]


def cmd_backend(args: argparse.Namespace, cells: list[tuple[str, float, int]]) -> None:
    rows = []
    for world, hz, seed in cells:
        drive = cell_drive(args, world, hz, seed)
        engine, params, dataset = engine_of(drive, args.run_overrides)
        saved = SlamEngine.restore(engine.inputs, params, state_path(args, drive))
        truth = dataset.ground_truth
        traj = saved.trajectory()
        odo = saved.odometry_at_scans().poses
        run = params.model_copy(update={"loop_closure": True})
        bp = with_overrides(backend_params(run), args.bp)
        c = correct(saved, run, bp)
        errs, yaw_errs = loop_errors(c, traj.t_ns, truth)
        s = c.graph.stats
        row = {
            "world": world,
            "hz": hz,
            "seed": seed,
            "bp": args.bp,
            "dr": ate(odo, traj.t_ns, truth),
            "filter": ate(traj.poses, traj.t_ns, truth),
            "loops": ate(c.poses, traj.t_ns, truth),
            "nodes": int(c.key.shape[0]),
            "stats": s.as_dict(),
            "active": c.graph.n_active,
            "calibration": calibration_stats(c.graph.calibration),
            "lidar": None if c.graph.lidar is None else c.graph.lidar.as_dict(),
            "bias": None if c.graph.bias is None else c.graph.bias.as_dict(),
            "loop_err_max": float(errs.max()) if errs.size else None,
            "loop_err_p90": float(np.percentile(errs, 90)) if errs.size else None,
            "false_0_5m": int((errs > 0.5).sum()),
            "loop_yaw_err_deg_max": float(yaw_errs.max()) if yaw_errs.size else None,
            "loop_yaw_err_deg_p90": float(np.percentile(yaw_errs, 90)) if yaw_errs.size else None,
            "seconds": c.seconds,
            "seconds_graph": c.seconds_graph,
            "drive": drive_truth(drive),
        }
        rows.append(row)
        print(line(row), flush=True)
        if args.json_out:
            args.json_out.write_text(json.dumps(rows, indent=2))
    f = np.array([r["filter"][0] for r in rows])
    lc = np.array([r["loops"][0] for r in rows])
    raw = np.array([r["loops"][1] for r in rows])
    print(
        f"cells {len(rows)}: mean aligned filter {f.mean():.3f} -> loops {lc.mean():.3f} m, "
        f"worst {f.max():.2f} -> {lc.max():.2f}, worst raw {raw.max():.2f}; better on "
        f"{int((lc < f - 1e-3).sum())}, worse on {int((lc > f + 1e-3).sum())}",
        flush=True,
    )


def line(r: dict[str, Any]) -> str:
    s = r["stats"]
    err = "-" if r["loop_err_max"] is None else f"{r['loop_err_max']:.2f}"
    yaw = "-"
    if r["loop_yaw_err_deg_max"] is not None:
        yaw = f"{r['loop_yaw_err_deg_p90']:.2f}/{r['loop_yaw_err_deg_max']:.2f} deg"
    cal = ""
    if r["calibration"]:
        c, d = r["calibration"], r["drive"]
        cal = (
            f"  scale {c['odometry_scale']:.4f} gyro {c['gyro_bias_deg_h']:+.1f} deg/h (wheels "
            f"{d['left_wheel_error_pct']:+.2f}/{d['right_wheel_error_pct']:+.2f} %, gyro "
            f"{d['gyro_bias_deg_h']:+.1f})"
        )
    if r["bias"]:
        b = r["bias"]
        cal += (
            f"  bias check: profile {b['gyro_bias_profiled_deg_h']:+.1f} deg/h, cost "
            f"{b['gyro_bias_cost_difference']:.1f}{' REPLACED' if b['gyro_bias_replaced'] else ''}"
        )
    return (
        f"{r['world']:<6} {r['hz']:>3g} Hz s{r['seed']}  DR {r['dr'][0]:5.2f}  filter "
        f"{r['filter'][0]:5.2f}/{r['filter'][1]:5.2f}  loops {r['loops'][0]:5.2f}/"
        f"{r['loops'][1]:5.2f}  ratio {r['loops'][0] / r['dr'][0]:.3f}  kept {s['accepted']:>3} "
        f"of {s['matched']:>4} (weak {s['rejected_weak']}, amb {s['rejected_ambiguous']}, "
        f"mah {s['rejected_mahalanobis']}, odo {s['rejected_odometry']}, "
        f"inc {s['rejected_inconsistent']})  "
        f"err max {err} >0.5m {r['false_0_5m']} yaw p90/max {yaw}  {r['seconds']:.1f} s{cal}"
    )


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line, with ``run_overrides`` (the ``--set`` items as a dict) and
    ``cells`` ((world, hz, seed) in the order they run)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", choices=["state", "backend"])
    parser.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "slam_bench")
    parser.add_argument(
        "--states", type=Path, default=Path(tempfile.gettempdir()) / "slam_loops_states"
    )
    parser.add_argument("--duration", type=float, default=600.0)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--worlds", nargs="+", default=list(MATRIX_WORLDS))
    parser.add_argument("--hz", type=float, nargs="+", default=list(MATRIX_HZ))
    parser.add_argument("--set", action="append", default=[], help="RunParams key=JSON value")
    parser.add_argument("--bp", action="append", default=[], help="BackendParams key=JSON")
    parser.add_argument("--json-out", type=Path)
    args = parser.parse_args(argv)
    args.run_overrides = {
        k: json.loads(v) for k, _, v in (item.partition("=") for item in args.set)
    }
    args.cells = [(w, h, s) for s in args.seeds for w in args.worlds for h in args.hz]
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    {"state": cmd_state, "backend": cmd_backend}[args.what](args, args.cells)
    return 0


if __name__ == "__main__":
    sys.exit(main())
