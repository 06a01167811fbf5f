"""Files a SLAM run leaves behind: trajectories, the occupancy map, a picture, a summary.

``trajectory.tum`` and ``trajectory.csv`` (ns, x, y, yaw) hold the estimate at every
processed scan; ``dead_reckoning.tum`` the odometry at the same stamps; ``occupancy.npy``
the log-odds (float32, row 0 = lowest y) with ``occupancy.json`` (origin, resolution,
shape, indexing); ``occupancy.png`` the map with north up; ``summary.json`` the rest.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from slam_core.grid import DenseMap, TiledGrid
from slam_core.io.tum import write_tum
from slam_core.trajectory import Trajectory

# Colours (RGB) of occupancy.png: the paper's scheme (occupied white, free black, path
# red) plus a distinct colour for cells never seen and for the dead-reckoned path.
COLOURS = {
    "unknown": (70, 70, 110),
    "free": (0, 0, 0),
    "occupied": (255, 255, 255),
    "path": (255, 40, 40),
    "dead_reckoning": (60, 160, 255),
}
MAX_PNG_SIDE = 8000  # pixels; larger maps are shrunk (max over blocks keeps walls visible)


def write_trajectory_csv(path: Path, traj: Trajectory) -> Path:
    """``ns,x,y,yaw`` with a header, stamps as exact integers, metres and radians."""
    with path.open("w") as fh:
        fh.write("ns,x,y,yaw\n")
        for t, (x, y, yaw) in zip(traj.t_ns, traj.poses, strict=True):
            fh.write(f"{int(t)},{x:.6f},{y:.6f},{yaw:.9f}\n")
    return path


def map_image(
    dense: DenseMap, paths: dict[str, np.ndarray], occupied_threshold: float = 0.0
) -> np.ndarray:
    """(H, W, 3) uint8 RGB picture of the map, north up.

    dense: the map; paths: name (a key of ``COLOURS``) -> (N, 2) world xy (m) to draw.
    Cells with log-odds > threshold are occupied, < -threshold free, else unknown.
    """
    lo = dense.log_odds
    step = max(1, int(np.ceil(max(lo.shape) / MAX_PNG_SIDE))) if lo.size else 1
    if step > 1:
        h, w = (lo.shape[0] // step) * step, (lo.shape[1] // step) * step
        blocks = lo[:h, :w].reshape(h // step, step, w // step, step)
        lo = np.where(blocks.max(axis=(1, 3)) > 0, blocks.max(axis=(1, 3)), blocks.min(axis=(1, 3)))
    img = np.empty((*lo.shape, 3), dtype=np.uint8)
    img[:] = COLOURS["unknown"]
    img[lo < -occupied_threshold] = COLOURS["free"]
    img[lo > occupied_threshold] = COLOURS["occupied"]
    cell = dense.resolution * step
    for name in ("dead_reckoning", "path"):
        if name not in paths or len(paths[name]) < 2:
            continue
        xy = paths[name]
        cols = (xy[:, 0] - dense.origin[0]) / cell
        rows = (xy[:, 1] - dense.origin[1]) / cell
        pts = np.stack([cols, rows], axis=1).round().astype(np.int32).reshape(-1, 1, 2)
        thickness = max(1, int(round(max(img.shape[:2]) / 1500)))
        cv2.polylines(img, [pts], False, COLOURS[name], thickness, lineType=cv2.LINE_AA)
    return img[::-1].copy()  # row 0 = lowest y in the map, top of the picture = north


def write_map(out_dir: Path, grid: TiledGrid, paths: dict[str, np.ndarray]) -> list[Path]:
    """occupancy.npy (log-odds), occupancy.json and occupancy.png in ``out_dir``."""
    dense = grid.to_dense()
    npy = out_dir / "occupancy.npy"
    np.save(npy, dense.log_odds)
    meta = {
        "origin": [float(v) for v in dense.origin],
        "resolution": dense.resolution,
        "shape": list(dense.log_odds.shape),
        "dtype": "float32",
        "values": "log-odds; 0 = unknown, > 0 occupied, < 0 free",
        "indexing": (
            "array[row, col] is the cell with lower-left corner (origin_x + col * res, "
            "origin_y + row * res); row 0 is the lowest y (the PNG is flipped: north up)"
        ),
        "first_cell": [dense.ix0, dense.iy0],
        "tiles": grid.n_tiles,
        "tile_size": grid.tile_size,
    }
    js = out_dir / "occupancy.json"
    js.write_text(json.dumps(meta, indent=2))
    png = out_dir / "occupancy.png"
    rgb = map_image(dense, paths)
    cv2.imwrite(str(png), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return [npy, js, png]


def write_run_files(
    out_dir: Path,
    trajectory: Trajectory,
    dead_reckoning: Trajectory,
    grid: TiledGrid,
    summary: dict[str, Any],
) -> list[Path]:
    """Every artefact of a run; returns the paths written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    tum = out_dir / "trajectory.tum"
    write_tum(tum, trajectory)
    written.append(tum)
    written.append(write_trajectory_csv(out_dir / "trajectory.csv", trajectory))
    dr = out_dir / "dead_reckoning.tum"
    write_tum(dr, dead_reckoning)
    written.append(dr)
    written += write_map(
        out_dir, grid, {"path": trajectory.xy, "dead_reckoning": dead_reckoning.xy}
    )
    js = out_dir / "summary.json"
    js.write_text(json.dumps(summary, indent=2, default=_json_default))
    written.append(js)
    return written


def _json_default(obj: object) -> object:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot write {type(obj).__name__} to JSON")
