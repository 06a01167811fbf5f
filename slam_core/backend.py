"""The run's final result: the filter's, or corrected by the pose-graph back end.

``slam run`` and the worker's texture and render stages both take the trajectory and map
from here, so a run with ``loop_closure`` gives the same artefacts either way. The back end
is a pure function of the engine's final state, so it needs no checkpoint of its own.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from slam_core.config import RunParams
from slam_core.engine import SlamEngine
from slam_core.errors import ParameterError
from slam_core.grid import TiledGrid
from slam_core.posegraph import (
    BackendParams,
    build_grid,
    keyframes,
    optimise_trajectory,
    scan_points,
)
from slam_core.trajectory import Trajectory


def final_result(
    engine: SlamEngine, params: RunParams
) -> tuple[Trajectory, TiledGrid, dict[str, Any]]:
    """(trajectory, grid, stats) of a finished engine; with ``params.loop_closure`` the
    trajectory is the back end's and the grid is rebuilt from it (``stats['loop_closure']``
    says what the back end did)."""
    trajectory, grid, stats = engine.result()
    if not params.loop_closure or len(trajectory) < 2:
        return trajectory, grid, stats
    began = time.perf_counter()
    poses = trajectory.poses
    d = params.loop_closure_keyframe
    n_nodes = len(keyframes(poses, d, np.inf)) if d > 0 else len(poses)
    if n_nodes > params.loop_closure_max_nodes:
        raise ParameterError(
            f"loop_closure: {n_nodes} back-end nodes exceed loop_closure_max_nodes "
            f"({params.loop_closure_max_nodes}); raise loop_closure_keyframe (now {d} m)"
        )
    translation = np.asarray(engine.inputs.lidar_extrinsic.translation, dtype=np.float64)
    points = scan_points(
        engine.processed_ranges(),
        engine.inputs.beam_directions(),
        translation,
        params.min_range,
        params.max_range,
        -np.inf if params.z_min is None else params.z_min,
        np.inf if params.z_max is None else params.z_max,
    )
    bp = BackendParams(
        log_odds_hit=params.log_odds_hit,
        log_odds_free=params.log_odds_free,
        log_odds_clamp=params.log_odds_clamp,
    )
    result = optimise_trajectory(
        poses,
        points,
        translation[:2],
        bp,
        keyframe_distance=d,
        odometry=engine.odometry_at_scans().poses,
    )
    corrected = Trajectory(trajectory.t_ns.copy(), result.poses)
    grid = build_grid(
        result.poses, points, translation[:2], params.resolution, None, bp, params.tile_size
    )
    stats = {
        **stats,
        "loop_closure": {
            "nodes": n_nodes,
            "loops": result.n_loops,
            "loops_active": result.n_loops_active,
            "rounds": list(result.rounds),
            "seconds": round(time.perf_counter() - began, 3),
        },
    }
    return corrected, grid, stats
