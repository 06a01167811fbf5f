"""How well any constant gyro bias can do on a drive: the limit behind the matrix's misses.

    .venv/bin/python bench/bench_bias_limit.py --states /tmp/s12/matrix --worlds suburb \\
        --hz 20 100 --seeds 1 --bias-deg-h drawn before_tail 8.5 [--set seed=1]

For each drive of the cells, the gyro's heading error against the truth (dead reckoning's
yaw minus the true yaw: the constant bias plus the angle random walk) and its
least-squares slope over the whole drive, before its last ``--tail-s`` seconds and over
them. Where a drive revisits nothing in its last minutes, the loops can tell the bias only
as the heading before the tail shows it, while the tail drifts at its own slope; the
difference is the angle random walk, which no constant bias removes.

Then ``bench_loops.py backend`` on the cells' saved filter states with the bias check's
answer replaced by each ``--bias-deg-h`` value (a number, or the drive's own ``drawn``
bias or one of the slopes: ``whole``, ``before_tail``, ``tail``), so the
error a perfectly estimated bias of either kind would give is measured, not guessed. The
other arguments (``--cache``, ``--states``, ``--set``, ``--bp``) are bench_loops.py's.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_loops
from bench_slam import drive_truth

from slam_core import posegraph_loops
from slam_core.io.dataset import open_dataset
from slam_core.io.tum import read_tum
from slam_core.motion import odometry_of
from slam_core.posegraph_bias import DEG_H, BiasCheck


def heading_slopes(drive: Path, tail_s: float) -> dict[str, float]:
    """deg/h: the drawn bias and the slopes of the gyro's heading error (whole drive,
    before the last ``tail_s`` seconds, those seconds), and the random walk's heading
    change over the tail (deg, the drawn bias taken out)."""
    odometry = odometry_of(open_dataset(drive))
    truth = read_tum(drive / "ground_truth.tum")
    t = (odometry.t_ns - odometry.t_ns[0]) * 1e-9
    true_yaw = np.interp(odometry.t_ns, truth.t_ns, np.unwrap(truth.poses[:, 2]))
    error = np.unwrap(odometry.poses[:, 2]) - true_yaw
    error -= error[0]
    drawn = drive_truth(drive)["gyro_bias_deg_h"]

    def slope(mask: np.ndarray) -> float:
        a = np.stack([t[mask], np.ones(int(mask.sum()))], axis=1)
        return float(np.linalg.lstsq(a, error[mask], rcond=None)[0][0] / DEG_H)

    tail = t >= t[-1] - tail_s
    walk = error - drawn * DEG_H * t
    return {
        "drawn": drawn,
        "whole": slope(np.ones_like(tail)),
        "before_tail": slope(~tail),
        "tail": slope(tail),
        "tail_walk_deg": float(np.degrees(walk[tail][-1] - walk[tail][0])),
    }


@contextlib.contextmanager
def forced_bias(deg_h: float) -> Iterator[None]:
    """The back end's bias check answering ``deg_h`` (as if its profile had replaced the
    fit), for a measurement of what that bias gives."""
    original = posegraph_loops.check_bias

    def forced(*args: object, **kwargs: object) -> BiasCheck:
        c = original(*args, **kwargs)  # type: ignore[arg-type]
        return BiasCheck(c.fitted, deg_h * DEG_H, float("inf"), True, c.noise, c.solves)

    posegraph_loops.check_bias = forced
    try:
        yield
    finally:
        posegraph_loops.check_bias = original


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument(
        "--bias-deg-h",
        nargs="+",
        default=["drawn", "before_tail"],
        help="deg/h, or a drive's own: drawn, whole, before_tail, tail",
    )
    parser.add_argument("--tail-s", type=float, default=180.0)
    args, rest = parser.parse_known_args(argv)
    loops_args = bench_loops.parse(["backend", *rest])
    cells = loops_args.cells
    slopes = {}
    for world, hz, seed in cells:
        s = heading_slopes(bench_loops.cell_drive(loops_args, world, hz, seed), args.tail_s)
        slopes[(world, hz, seed)] = s
        print(
            f"{world} {hz:g} Hz s{seed}: gyro bias drawn {s['drawn']:+.2f} deg/h; heading "
            f"error slope whole {s['whole']:+.2f}, before the last {args.tail_s:g} s "
            f"{s['before_tail']:+.2f}, in them {s['tail']:+.2f} deg/h; angle random walk "
            f"over them {s['tail_walk_deg']:+.3f} deg",
            flush=True,
        )
    for value in args.bias_deg_h:
        for cell in cells:
            known = slopes[cell]
            deg_h = known[value] if value in known else float(value)
            print(f"-- {cell[0]} {cell[1]:g} Hz s{cell[2]}: bias {deg_h:+.2f} deg/h ({value})")
            only = ["--worlds", cell[0], "--hz", str(cell[1]), "--seeds", str(cell[2])]
            with forced_bias(deg_h):
                bench_loops.main(["backend", *rest, *only])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
