"""The run's final result: the filter's, or corrected by the pose-graph back end.

``slam run`` and the worker take the trajectory and map from here, so a run with
``loop_closure`` gives the same artefacts either way. The back end is a pure function of
the engine's final state (its poses, the processed scans and the odometry), so it needs
no checkpoint of its own and a chunked run gives the same bytes as an uninterrupted one.

With ``loop_closure``: keyframes of the filter's trajectory (``slam_core.posegraph_loops``,
thinned when a drive has more than ``BackendParams.max_nodes``), loop closure over them,
every pose carried with the correction of its keyframes, and the map rebuilt from the
corrected poses at the engine's own update spacing.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from slam_core.config import RunParams
from slam_core.engine import SlamEngine
from slam_core.grid import TiledGrid
from slam_core.posegraph_bias import still_heading_noise
from slam_core.posegraph_loops import (
    GOOD_GYRO,
    BackendParams,
    BackendResult,
    carry,
    keyframes,
    optimise_keyframes,
    thinned_keyframes,
)
from slam_core.posegraph_match import KeyframeScans, MapModel, build_grid, scan_points
from slam_core.result import RunResult
from slam_core.trajectory import Trajectory


def backend_params(params: RunParams) -> BackendParams:
    """The back end's settings for a run: lengths scaled to its cell size, the run's
    log-odds and incidence-aware misses (``free_stop``) for the submaps and the rebuilt
    map, the calibrated odometry chain (``GOOD_GYRO``) when the heading prior says the
    gyro holds, ``loop_closure_keyframe`` when set."""
    overrides: dict[str, object] = {
        "map_model": MapModel(
            params.log_odds_hit, params.log_odds_free, params.log_odds_clamp, params.free_stop
        )
    }
    if params.heading_sigma_deg is not None:
        overrides.update(GOOD_GYRO)
    if params.loop_closure_keyframe > 0:
        overrides["keyframe_distance"] = params.loop_closure_keyframe
    return BackendParams.for_resolution(params.resolution, **overrides)


def gyro_noise(
    engine: SlamEngine, t_ns: np.ndarray, odometry: np.ndarray, bp: BackendParams
) -> float | None:
    """The gyro's angle random walk for the bias check (rad/sqrt(s)): measured where the
    vehicle stood still, else (a drive without stops) on the gyro's own samples."""
    still = still_heading_noise(t_ns, odometry, bp.bias.min_still_s)
    return engine.inputs.gyro_noise if still is None else still


@dataclass
class Correction:
    """What the back end made of a finished engine: the keyframes ``key`` (K,) (scan
    indices) at ``distance`` m, the graph's result on them, every scan's ``poses`` (N, 3)
    carried with it, the ``grid`` rebuilt along them, and the seconds taken."""

    key: np.ndarray
    distance: float
    graph: BackendResult
    poses: np.ndarray
    mapped: np.ndarray
    grid: TiledGrid
    seconds_graph: float
    seconds: float


def correct(engine: SlamEngine, params: RunParams, bp: BackendParams | None = None) -> Correction:
    """Loop closure over a finished engine's trajectory (``backend_params(params)`` unless
    ``bp`` is given), every pose carried with its keyframes' correction, the map rebuilt."""
    began = time.perf_counter()
    bp = backend_params(params) if bp is None else bp
    trajectory = engine.trajectory()
    poses = trajectory.poses
    key, distance = thinned_keyframes(poses, trajectory.t_ns, bp)
    translation = np.asarray(engine.inputs.lidar_extrinsic.translation, dtype=np.float64)
    directions = engine.inputs.beam_directions()
    ranges = engine.processed_ranges()
    z_min = -np.inf if params.z_min is None else params.z_min
    z_max = np.inf if params.z_max is None else params.z_max

    def points_of(index: np.ndarray) -> list[np.ndarray]:
        return scan_points(
            ranges[index], directions, translation, params.min_range, params.max_range, z_min, z_max
        )

    odometry = engine.odometry_at_scans().poses
    graph = optimise_keyframes(
        KeyframeScans(poses[key], points_of(key), translation[:2]),
        bp,
        odometry[key],
        trajectory.t_ns[key].astype(np.float64) * 1e-9,
        gyro_noise(engine, trajectory.t_ns, odometry, bp) if bp.bias_check else None,
    )
    solved = time.perf_counter()
    corrected = carry(poses, key, graph.poses)
    # the map at the engine's update spacing, along the corrected path
    mapped = keyframes(corrected, params.update_distance, params.update_yaw or np.inf)
    grid = build_grid(
        KeyframeScans(corrected[mapped], points_of(mapped), translation[:2]),
        params.resolution,
        None,
        bp.map_model,
        params.tile_size,
    )
    return Correction(
        key,
        distance,
        graph,
        corrected,
        mapped,
        grid,
        solved - began,
        time.perf_counter() - began,
    )


def calibration_stats(calibration: tuple[float, float] | None) -> dict[str, float]:
    """The odometry's calibration for summary.json (scale, gyro bias in deg/h)."""
    if calibration is None:
        return {}
    scale, bias = calibration
    bias_deg_h = float(np.degrees(bias)) * 3600.0
    return {"odometry_scale": round(scale, 6), "gyro_bias_deg_h": round(bias_deg_h, 4)}


def final_result(engine: SlamEngine, params: RunParams) -> RunResult:
    """The trajectory, grid and stats of a finished engine; with ``params.loop_closure`` the
    trajectory is the back end's and the grid is rebuilt from it (``stats['loop_closure']``
    says what the back end did, and whether it thinned the keyframes)."""
    trajectory, grid, stats = engine.result()
    if not params.loop_closure or len(trajectory) < 2:
        return RunResult(trajectory, grid, stats)
    bp = backend_params(params)
    c = correct(engine, params, bp)
    stats = {
        **stats,
        "loop_closure": {
            "nodes": int(c.key.shape[0]),
            "keyframe_distance": round(c.distance, 6),
            "thinned": bool(c.distance > bp.keyframe_distance),
            "max_nodes": bp.max_nodes,
            "loops": len(c.graph.loops),
            "loops_active": c.graph.n_active,
            **calibration_stats(c.graph.calibration),
            **({} if c.graph.lidar is None else c.graph.lidar.as_dict()),
            **({} if c.graph.bias is None else c.graph.bias.as_dict()),
            **c.graph.stats.as_dict(),
            "map_scans": int(c.mapped.shape[0]),
            "seconds": round(c.seconds, 3),
            "seconds_graph": round(c.seconds_graph, 3),
        },
    }
    return RunResult(Trajectory(trajectory.t_ns.copy(), c.poses), c.grid, stats)
