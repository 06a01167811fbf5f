"""Figures at the edge of the core: path plots (PAPER.md Fig. 1)."""

from __future__ import annotations

from pathlib import Path

from slam_core.trajectory import Trajectory


def plot_paths(path: Path, trajectories: dict[str, Trajectory], title: str = "") -> None:
    """Save a PNG of one or more planar paths, equal axes, start and end marked."""
    # deferred: matplotlib takes about a second to load and only this plot needs it
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 8), dpi=110)
    for label, traj in trajectories.items():
        ax.plot(traj.xy[:, 0], traj.xy[:, 1], lw=1.2, label=label)
        ax.plot(*traj.xy[0], "go", ms=5)
        ax.plot(*traj.xy[-1], "rs", ms=5)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
