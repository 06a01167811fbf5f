"""The back end alone on saved CARMEN filter states (the laser logs' bench_loops.py).

The back end is a pure function of the engine's final state (slam_core/backend.py), so the
filter runs once per log and drift seed (``state``, as bench_carmen.py runs it: the
profile chosen from the log, derived drifting odometry) and back-end variants then run on
the restored state in seconds (``backend``):

    .venv/bin/python bench/bench_carmen_backend.py state [--logs aces intel] [--seeds 0 1 2]
    .venv/bin/python bench/bench_carmen_backend.py backend --bp max_second=0.95

``--bp key=JSON`` overrides a ``BackendParams`` field. Each row: the filter's, the back
end's and the odometry's aligned ATE against the log's reference (GMapping's corrected
poses), the loops' counts, and the kept loops' error against the reference's relative
pose of their keyframes (max, and how many are off by more than 0.1 m).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_carmen import DRIFT, SHARED
from bench_loops import ate, with_overrides

from slam_core import se2
from slam_core.backend import Correction, backend_params, correct
from slam_core.calibration import Extrinsic
from slam_core.config import RunParams
from slam_core.engine import SlamEngine, SlamInputs
from slam_core.io.carmen import LIDAR_HEIGHT_M, read_carmen
from slam_core.io.convert import odometry_path
from slam_core.profiles import resolve as resolve_profile
from slam_core.trajectory import Trajectory


def engine_of(name: str, seed: int) -> tuple[SlamEngine, RunParams, Trajectory]:
    """A fresh engine of the log with drift seed ``seed`` as bench_carmen.py builds it,
    its run parameters and the log's reference trajectory."""
    log = read_carmen(SHARED / f"{name}-corrected.log.gz")
    inputs = SlamInputs(
        scan_t=log.scan_t,
        ranges=log.ranges,
        beam_angles=log.beam_angles,
        lidar_extrinsic=Extrinsic(np.eye(3), np.array([log.laser_offset_x, 0.0, LIDAR_HEIGHT_M])),
        odometry=odometry_path(log, DRIFT, seed).trajectory,
    )
    params, _ = resolve_profile(RunParams.parse({"seed": seed}), inputs)
    return SlamEngine(inputs, params), params, log.reference


def loop_errors(c: Correction, t_ns: np.ndarray, reference: Trajectory) -> np.ndarray:
    """(L,) each kept loop's position error (m) against the reference's relative pose of
    its keyframes, in the loop's best constrained direction (the smallest axis of its
    covariance: across a corridor for a ridge loop; for an isotropic one, the largest
    error)."""
    if not c.graph.loops:
        return np.zeros(0)
    ref = reference.interpolate(t_ns[c.key])
    out = []
    for lp in c.graph.loops:
        e = lp.z[:2] - se2.between(ref[lp.j], ref[lp.i])[:2]
        evals, evecs = np.linalg.eigh(lp.cov[:2, :2])
        aniso = evals[1] > 1.01 * evals[0]
        out.append(abs(float(e @ evecs[:, 0])) if aniso else float(np.hypot(*e)))
    return np.array(out)


def state_file(args: argparse.Namespace, name: str, seed: int) -> Path:
    return args.states / f"{name}_drift{seed}.npz"


def cmd_state(args: argparse.Namespace) -> None:
    args.states.mkdir(parents=True, exist_ok=True)
    for name in args.logs:
        for seed in args.seeds:
            out = state_file(args, name, seed)
            if out.is_file():
                continue
            t0 = time.perf_counter()
            engine, _, _ = engine_of(name, seed)
            engine.run()
            engine.save_state(out)
            print(f"{name} s{seed}: filter {time.perf_counter() - t0:.1f} s", flush=True)


def backend_row(args: argparse.Namespace, name: str, seed: int) -> dict[str, Any]:
    engine, params, reference = engine_of(name, seed)
    saved = SlamEngine.restore(engine.inputs, params, state_file(args, name, seed))
    traj = saved.trajectory()
    bp = with_overrides(backend_params(params), args.bp)
    c = correct(saved, params, bp)
    errs = loop_errors(c, traj.t_ns, reference)
    return {
        "log": name,
        "seed": seed,
        "bp": args.bp,
        "dr": ate(saved.odometry_at_scans().poses, traj.t_ns, reference),
        "filter": ate(traj.poses, traj.t_ns, reference),
        "slam": ate(c.poses, traj.t_ns, reference),
        "nodes": int(c.key.shape[0]),
        "stats": c.graph.stats.as_dict(),
        "active": c.graph.n_active,
        "loop_err_max": float(errs.max()) if errs.size else None,
        "loop_err_p90": float(np.percentile(errs, 90)) if errs.size else None,
        "off_0_1m": int((errs > 0.1).sum()),
        "seconds": c.seconds,
        "calibration": c.graph.calibration,
    }


def line(r: dict[str, Any]) -> str:
    s = r["stats"]
    err = "-" if r["loop_err_max"] is None else f"{r['loop_err_max']:.3f}"
    return (
        f"{r['log']:<5} s{r['seed']}  DR {r['dr'][0]:6.2f}  filter {r['filter'][0]:6.3f}  "
        f"SLAM {r['slam'][0]:6.3f}/{r['slam'][1]:6.3f}  kept {s['accepted']:>3}/{r['active']:>3} "
        f"of {s['matched']:>4} (weak {s['rejected_weak']}, amb {s['rejected_ambiguous']}, "
        f"mah {s['rejected_mahalanobis']}, inc {s['rejected_inconsistent']})  "
        f"loop err max {err} >0.1m {r['off_0_1m']}  {r['seconds']:.1f} s{calibration(r)}"
    )


def calibration(r: dict[str, Any]) -> str:
    """The odometry's calibration, if the back end made one (scale, gyro bias deg/s)."""
    cal = r.get("calibration")
    return "" if cal is None else f"  scale {cal[0]:.4f} bias {np.degrees(cal[1]):.4f} deg/s"


def cmd_backend(args: argparse.Namespace) -> None:
    rows = []
    for name in args.logs:
        for seed in args.seeds:
            rows.append(backend_row(args, name, seed))
            print(line(rows[-1]), flush=True)
            if args.json_out:
                args.json_out.write_text(json.dumps(rows, indent=2))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", choices=["state", "backend"])
    parser.add_argument("--logs", nargs="+", default=["aces", "intel"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument(
        "--states", type=Path, default=Path(tempfile.gettempdir()) / "slam_carmen_states"
    )
    parser.add_argument("--bp", action="append", default=[], help="BackendParams key=JSON")
    parser.add_argument("--json-out", type=Path, default=None)
    args = parser.parse_args(argv)
    print(f"back end overrides: {args.bp}", flush=True)
    {"state": cmd_state, "backend": cmd_backend}[args.what](args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
