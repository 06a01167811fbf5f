"""What a finished run produced: the one result every output is made from."""

from __future__ import annotations

from typing import Any, NamedTuple

from slam_core.grid import TiledGrid
from slam_core.trajectory import Trajectory


class RunResult(NamedTuple):
    """The final trajectory and map of a run, and the statistics that go into
    ``summary.json`` (the filter's counters and timings; with loop closure, the back end's
    report under ``loop_closure``; the profile chosen). A tuple, so ``traj, grid, stats =
    result`` reads it too."""

    trajectory: Trajectory
    grid: TiledGrid
    stats: dict[str, Any]
