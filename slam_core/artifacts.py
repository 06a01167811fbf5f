"""Files a SLAM run leaves behind: trajectories, the occupancy map, pictures, a summary.

``trajectory.tum``, ``trajectory.csv`` (ns, x, y, yaw) and ``trajectory.kitti`` (3x4
poses) hold the estimate at every processed scan; ``dead_reckoning.tum`` the odometry at
the same stamps; ``occupancy.npy`` the log-odds (float32, row 0 = lowest y) with
``occupancy.json`` (origin, resolution, shape, indexing); ``map.pgm`` + ``map.yaml`` the
same map for ROS map_server; ``occupancy.png`` the map with north up, a scale bar and a
legend; ``points.ply`` the map as points; ``summary.json`` the rest.
"""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from slam_core.errors import SlamError
from slam_core.grid import DenseMap, TiledGrid
from slam_core.io.kitti import write_kitti
from slam_core.io.mapserver import write_map_server
from slam_core.io.ply import VERTEX, write_vertices
from slam_core.io.tum import write_tum
from slam_core.mapdraw import (
    COLOURS,
    annotate,
    draw_markers,
    paint_texture,
    thicken_walls,
    two_colours,
    wall_thickness,
)
from slam_core.trajectory import Trajectory

MAX_PNG_SIDE = 8000  # pixels; larger maps are shrunk (max over blocks keeps walls visible)
# (RGB image north up, (H, W) coverage mask, world xy of its lower-left corner, cell size m)
TextureImage = tuple[np.ndarray, np.ndarray, tuple[float, float], float]
LABEL_OCCUPIED, LABEL_ROAD = 1, 2  # points.ply vertex labels
WALL_GREY = (200, 200, 200)


def write_trajectory_csv(path: Path, traj: Trajectory) -> Path:
    """``ns,x,y,yaw`` with a header, stamps as exact integers, metres and radians."""
    with path.open("w") as fh:
        fh.write("ns,x,y,yaw\n")
        # Lists: Python numbers format about twice as fast as numpy scalars, the same text.
        for t, (x, y, yaw) in zip(traj.t_ns.tolist(), traj.poses.tolist(), strict=True):
            fh.write(f"{t},{x:.6f},{y:.6f},{yaw:.9f}\n")
    return path


def _reduced(dense: DenseMap) -> tuple[np.ndarray, int]:
    """The log-odds shrunk by an integer step to at most MAX_PNG_SIDE (a block is occupied
    if any cell is, else free if any is), and the step."""
    lo = dense.log_odds
    step = max(1, int(np.ceil(max(lo.shape) / MAX_PNG_SIDE))) if lo.size else 1
    if step > 1:
        h, w = (lo.shape[0] // step) * step, (lo.shape[1] // step) * step
        blocks = lo[:h, :w].reshape(h // step, step, w // step, step)
        hi, low = blocks.max(axis=(1, 3)), blocks.min(axis=(1, 3))
        lo = np.where(hi > 0, hi, low)
    return lo, step


def map_image(
    dense: DenseMap,
    paths: dict[str, np.ndarray],
    occupied_threshold: float = 0.0,
    texture: TextureImage | None = None,
    caption: str = "",
) -> np.ndarray:
    """(H, W, 3) uint8 RGB picture of the map, north up, with a strip below it (scale bar,
    legend, caption).

    dense: the map; paths: name (a key of ``COLOURS``) -> (N, 2) world xy (m) to draw; the
    SLAM path's first and last points get the start and end markers. Cells with log-odds
    > threshold are occupied (walls drawn >= 2 px), < -threshold free, else unknown.
    ``texture`` is painted under the free cells.
    """
    lo, step = _reduced(dense)
    cell = dense.resolution * step
    free = lo < -occupied_threshold
    img = two_colours(free, COLOURS["unknown"], COLOURS["free"])
    if texture is not None and lo.size:
        paint_texture(img, dense.origin, cell, *texture, where=free)
    img = img[::-1].copy()  # row 0 = lowest y in the map, top of the picture = north
    walls = thicken_walls((lo > occupied_threshold)[::-1], wall_thickness(max(img.shape[:2])))
    img[walls] = COLOURS["occupied"]

    def to_px(xy: np.ndarray) -> np.ndarray:
        cols = (xy[:, 0] - dense.origin[0]) / cell
        rows = lo.shape[0] - (xy[:, 1] - dense.origin[1]) / cell
        return np.stack([cols, rows], axis=1).round().astype(np.int32)

    thickness = max(2, round(max(img.shape[:2]) / 800))
    for name in ("dead_reckoning", "path"):
        if name not in paths or len(paths[name]) < 2:
            continue
        pts = to_px(paths[name]).reshape(-1, 1, 2)
        cv2.polylines(img, [pts], False, COLOURS[name], thickness, lineType=cv2.LINE_AA)
    if "path" in paths and len(paths["path"]) >= 1:
        ends = to_px(paths["path"][[0, -1]])
        draw_markers(img, ends[0], ends[1])
    return annotate(img, cell, caption)


def _write_png(path: Path, rgb: np.ndarray) -> Path:
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise SlamError(f"could not write {path}")
    return path


def _caption(dense: DenseMap) -> str:
    h, w = dense.log_odds.shape
    return (
        f"{w * dense.resolution:.0f} x {h * dense.resolution:.0f} m, {dense.resolution:g} m cells"
    )


def write_map(
    out_dir: Path,
    grid: TiledGrid,
    paths: dict[str, np.ndarray],
    texture: TextureImage | None = None,
) -> list[Path]:
    """occupancy.npy (log-odds), occupancy.json, occupancy.png, map.pgm + map.yaml (ROS
    map_server), and with ``texture`` occupancy_texture.png, in ``out_dir``."""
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
    caption = _caption(dense)
    written = [
        npy,
        js,
        _write_png(out_dir / "occupancy.png", map_image(dense, paths, caption=caption)),
    ]
    written += write_map_server(out_dir, dense)
    if texture is not None:
        picture = map_image(dense, paths, texture=texture, caption=caption)
        written.append(_write_png(out_dir / "occupancy_texture.png", picture))
    written.append(write_points(out_dir / "points.ply", dense, texture))
    return written


def _texture_colour(xy: np.ndarray, texture: TextureImage | None) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) uint8 texture colour at (N, 2) world points and (N,) bool: covered there."""
    rgb = np.zeros((len(xy), 3), np.uint8)
    if texture is None:
        return rgb, np.zeros(len(xy), bool)
    tex_rgb, tex_mask, (ox, oy), cell = texture
    col = np.floor((xy[:, 0] - ox) / cell).astype(np.int64)
    row = tex_rgb.shape[0] - 1 - np.floor((xy[:, 1] - oy) / cell).astype(np.int64)
    ok = (col >= 0) & (row >= 0) & (col < tex_rgb.shape[1]) & (row < tex_rgb.shape[0])
    ok[ok] = tex_mask[row[ok], col[ok]]
    rgb[ok] = tex_rgb[row[ok], col[ok]]
    return rgb, ok


def write_points(
    path: Path, dense: DenseMap, texture: TextureImage | None, band_cells: int = 1 << 20
) -> Path:
    """points.ply: the centre of every occupied cell (label 1; the texture's colour where
    it covers the cell, else light grey) and, with a texture, of every textured road cell
    (label 2, its colour), at z = 0 in the world frame (m); the texture is read in bands of
    about ``band_cells`` cells."""
    rows, cols = np.nonzero(dense.log_odds > 0)
    walls = np.stack(
        [dense.origin[0] + (cols + 0.5) * dense.resolution,
         dense.origin[1] + (rows + 0.5) * dense.resolution], axis=1
    )  # fmt: skip
    wall_rgb, covered = _texture_colour(walls, texture)
    wall_rgb[~covered] = WALL_GREY
    roads = 0 if texture is None else int(np.count_nonzero(texture[1]))
    # Records filled in place (z = 0), the road cells by bands of texture rows: a city's
    # texture has millions of road cells, whose float64 coordinates at once took a GB.
    vertices = np.zeros(len(walls) + roads, VERTEX)
    _fill_vertices(vertices[: len(walls)], walls, wall_rgb, LABEL_OCCUPIED)
    if texture is not None:
        tex_rgb, tex_mask, (ox, oy), cell = texture
        start, band = len(walls), max(1, band_cells // max(tex_mask.shape[1], 1))
        for r0 in range(0, tex_mask.shape[0], band):
            r, c = np.nonzero(tex_mask[r0 : r0 + band])
            r += r0
            xy = np.stack([ox + (c + 0.5) * cell, oy + (tex_rgb.shape[0] - r - 0.5) * cell], 1)
            _fill_vertices(vertices[start : start + len(r)], xy, tex_rgb[r, c], LABEL_ROAD)
            start += len(r)
    comment = (
        "slam-service map points, world frame, metres\nlabel 1 = occupied cell, 2 = road texture"
    )
    return write_vertices(path, vertices, comment)


def _fill_vertices(records: np.ndarray, xy: np.ndarray, rgb: np.ndarray, label: int) -> None:
    """Set (N,) PLY records from (N, 2) world points (m), (N, 3) uint8 colours, a label."""
    records["x"], records["y"] = xy[:, 0], xy[:, 1]
    records["red"], records["green"], records["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    records["label"] = label


def write_run_files(
    out_dir: Path,
    trajectory: Trajectory,
    dead_reckoning: Trajectory,
    grid: TiledGrid,
    summary: dict[str, Any],
    texture: TextureImage | None = None,
) -> list[Path]:
    """The trajectories (TUM, CSV, KITTI), the map files (``write_map``) and summary.json;
    returns the paths written."""
    written = write_run_data(out_dir, trajectory, dead_reckoning, grid, texture)
    return [*written, write_summary(out_dir, summary)]


def write_run_data(
    out_dir: Path,
    trajectory: Trajectory,
    dead_reckoning: Trajectory,
    grid: TiledGrid,
    texture: TextureImage | None = None,
) -> list[Path]:
    """:func:`write_run_files` without the summary (whose timings may wait for these)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"path": trajectory.xy, "dead_reckoning": dead_reckoning.xy}
    # The map files (numpy and OpenCV, mostly outside the GIL) are drawn and encoded on a
    # thread while this one formats the trajectories' text (Python, holding it).
    with ThreadPoolExecutor(max_workers=1) as pool:
        maps = pool.submit(write_map, out_dir, grid, paths, texture)
        written = []
        tum = out_dir / "trajectory.tum"
        write_tum(tum, trajectory)
        written.append(tum)
        written.append(write_trajectory_csv(out_dir / "trajectory.csv", trajectory))
        written.append(write_kitti(out_dir / "trajectory.kitti", trajectory))
        dr = out_dir / "dead_reckoning.tum"
        write_tum(dr, dead_reckoning)
        written.append(dr)
        written += maps.result()
    return written


def write_summary(out_dir: Path, summary: dict[str, Any]) -> Path:
    js = out_dir / "summary.json"
    js.write_text(json.dumps(summary, indent=2, default=_json_default))
    return js


def _json_default(obj: object) -> object:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot write {type(obj).__name__} to JSON")
