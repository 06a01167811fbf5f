"""Compiled 3D ray casting against oriented boxes and the ground plane z = 0.

Boxes are prisms standing on the ground, rotated about z: buildings, parked cars and
poles. A 2D uniform grid over their footprints (CSR lists of box ids per cell) lets each
ray visit only the cells under its 2D projection (Amanatides-Woo traversal), so a scan
costs the cells it crosses, not the number of boxes in the city.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from slam_core.errors import GeometryError

# Box table columns: centre x, y; half length along the box's own x, y; cos, sin of its
# yaw; bottom and top z. World frame, metres.
BOX_COLUMNS = 8


# A BoxGrid as numba takes it (a dataclass cannot be passed in): boxes, origin_x,
# origin_y, cell_m, nx, ny, cell_start, cell_items.
GridArgs = tuple[np.ndarray, float, float, float, int, int, np.ndarray, np.ndarray]


@dataclass(frozen=True)
class BoxGrid:
    """Boxes and their 2D acceleration grid.

    ``boxes``: (K, 8) float64 [cx, cy, hx, hy, cos yaw, sin yaw, z_min, z_max], world frame, m.
    ``cell_start``: (nx * ny + 1,) int64 CSR offsets into ``cell_items`` (row = iy * nx + ix).
    ``cell_items``: (M,) int64 box indices.
    """

    boxes: np.ndarray
    origin_x: float
    origin_y: float
    cell_m: float
    nx: int
    ny: int
    cell_start: np.ndarray
    cell_items: np.ndarray

    def kernel_args(self) -> GridArgs:
        """The grid as the compiled functions take it (see ``GridArgs``)."""
        return (
            self.boxes, self.origin_x, self.origin_y, self.cell_m, self.nx, self.ny,
            self.cell_start, self.cell_items,
        )  # fmt: skip


def box_table(
    centre: np.ndarray, half: np.ndarray, yaw: np.ndarray, z_range: np.ndarray
) -> np.ndarray:
    """(K, 8) box table from (K, 2) centres, (K, 2) half sizes (m), (K,) yaw (rad), (K, 2) z."""
    k = centre.shape[0]
    if centre.shape != (k, 2) or half.shape != (k, 2) or yaw.shape != (k,):
        raise GeometryError("box_table needs centre (K, 2), half (K, 2), yaw (K,)")
    if z_range.shape != (k, 2) or np.any(half <= 0) or np.any(z_range[:, 1] <= z_range[:, 0]):
        raise GeometryError("boxes need positive sizes and z_max > z_min")
    return np.column_stack([centre, half, np.cos(yaw), np.sin(yaw), z_range]).astype(np.float64)


def build_grid(boxes: np.ndarray, cell_m: float = 4.0, margin_m: float = 1.0) -> BoxGrid:
    """Bin the (K, 8) ``boxes`` into square cells of ``cell_m`` metres by their 2D bounds."""
    if boxes.ndim != 2 or boxes.shape[1] != BOX_COLUMNS:
        raise GeometryError(f"boxes must be (K, {BOX_COLUMNS}), got {boxes.shape}")
    if cell_m <= 0:
        raise GeometryError("cell size must be positive")
    if boxes.shape[0] == 0:
        return BoxGrid(boxes, 0.0, 0.0, cell_m, 1, 1, np.zeros(2, np.int64), np.zeros(0, np.int64))
    ext_x = np.abs(boxes[:, 4]) * boxes[:, 2] + np.abs(boxes[:, 5]) * boxes[:, 3]
    ext_y = np.abs(boxes[:, 5]) * boxes[:, 2] + np.abs(boxes[:, 4]) * boxes[:, 3]
    lo_x, hi_x = boxes[:, 0] - ext_x, boxes[:, 0] + ext_x
    lo_y, hi_y = boxes[:, 1] - ext_y, boxes[:, 1] + ext_y
    origin_x, origin_y = float(lo_x.min() - margin_m), float(lo_y.min() - margin_m)
    nx = int(np.ceil((hi_x.max() + margin_m - origin_x) / cell_m))
    ny = int(np.ceil((hi_y.max() + margin_m - origin_y) / cell_m))
    ix0 = np.floor((lo_x - origin_x) / cell_m).astype(np.int64)
    ix1 = np.floor((hi_x - origin_x) / cell_m).astype(np.int64)
    iy0 = np.floor((lo_y - origin_y) / cell_m).astype(np.int64)
    iy1 = np.floor((hi_y - origin_y) / cell_m).astype(np.int64)
    cell_start, cell_items = _fill_cells(ix0, ix1, iy0, iy1, nx, ny)
    return BoxGrid(boxes, origin_x, origin_y, float(cell_m), nx, ny, cell_start, cell_items)


@nb.njit(cache=True)
def _fill_cells(
    ix0: np.ndarray, ix1: np.ndarray, iy0: np.ndarray, iy1: np.ndarray, nx: int, ny: int
) -> tuple[np.ndarray, np.ndarray]:
    counts = np.zeros(nx * ny + 1, np.int64)
    for k in range(ix0.shape[0]):
        for iy in range(iy0[k], iy1[k] + 1):
            for ix in range(ix0[k], ix1[k] + 1):
                counts[iy * nx + ix + 1] += 1
    start = np.cumsum(counts)
    items = np.empty(start[-1], np.int64)
    fill = start[:-1].copy()
    for k in range(ix0.shape[0]):
        for iy in range(iy0[k], iy1[k] + 1):
            for ix in range(ix0[k], ix1[k] + 1):
                items[fill[iy * nx + ix]] = k
                fill[iy * nx + ix] += 1
    return start, items


@nb.njit(cache=True, inline="always")
def _slab(o: float, d: float, lo: float, hi: float, t0: float, t1: float) -> tuple[float, float]:
    # Narrow [t0, t1] to where o + t d lies in [lo, hi]; empty interval as t0 > t1.
    if abs(d) < 1e-12:
        if o < lo or o > hi:
            return 1.0, 0.0
        return t0, t1
    return narrow(t0, t1, (lo - o) / d, (hi - o) / d)


@nb.njit(cache=True, inline="always")
def narrow(t0: float, t1: float, ta: float, tb: float) -> tuple[float, float]:
    """[t0, t1] cut to the slab the ray is in between distances ta and tb (either order)."""
    if ta > tb:
        ta, tb = tb, ta
    return max(t0, ta), min(t1, tb)


@nb.njit(cache=True, inline="always")
def entry_cell(
    px: float, py: float, origin_x: float, origin_y: float, cell_m: float, nx: int, ny: int
) -> tuple[int, int]:
    """The grid cell (ix, iy) of the point (px, py), clamped into the grid (a ray's entry)."""
    ix = min(max(int(np.floor((px - origin_x) / cell_m)), 0), nx - 1)
    iy = min(max(int(np.floor((py - origin_y) / cell_m)), 0), ny - 1)
    return ix, iy


@nb.njit(cache=True, inline="always")
def first_borders(
    ix: int, iy: int, dx: float, dy: float, origin_x: float, origin_y: float, cell_m: float
) -> tuple[float, float]:
    """The x and y of the first cell borders ahead of a ray in cell (ix, iy), heading d."""
    border_x = origin_x + (ix + (1 if dx > 0 else 0)) * cell_m
    border_y = origin_y + (iy + (1 if dy > 0 else 0)) * cell_m
    return border_x, border_y


@nb.njit(cache=True, inline="always")
def _borders(o: float, d: float, border: float, cell_m: float) -> tuple[float, float]:
    # Along one axis: the distance to the first cell ``border`` ahead and between borders.
    if abs(d) > 1e-12:
        return (border - o) / d, cell_m / abs(d)
    return np.inf, np.inf


@nb.njit(cache=True, inline="always")
def next_cell(
    ix: int,
    iy: int,
    t_max_x: float,
    t_max_y: float,
    step_x: int,
    step_y: int,
    t_delta_x: float,
    t_delta_y: float,
    nx: int,
    ny: int,
) -> tuple[int, int, float, float, bool]:
    """One Amanatides-Woo step into the next cell along the ray: the new (ix, iy), the
    distances to its next x and y cell borders, and whether it is still inside the grid."""
    if t_max_x < t_max_y:
        ix += step_x
        return ix, iy, t_max_x + t_delta_x, t_max_y, 0 <= ix < nx
    iy += step_y
    return ix, iy, t_max_x, t_max_y + t_delta_y, 0 <= iy < ny


@nb.njit(cache=True)
def _hit_box(
    boxes: np.ndarray, k: int, ox: float, oy: float, oz: float, dx: float, dy: float, dz: float
) -> float:
    """Entry distance of the ray into box k, or inf (origins inside a box see nothing of it)."""
    c, s = boxes[k, 4], boxes[k, 5]
    rx, ry = ox - boxes[k, 0], oy - boxes[k, 1]
    lx, ly = c * rx + s * ry, -s * rx + c * ry
    ldx, ldy = c * dx + s * dy, -s * dx + c * dy
    t0, t1 = _slab(lx, ldx, -boxes[k, 2], boxes[k, 2], 0.0, np.inf)
    t0, t1 = _slab(ly, ldy, -boxes[k, 3], boxes[k, 3], t0, t1)
    t0, t1 = _slab(oz, dz, boxes[k, 6], boxes[k, 7], t0, t1)
    if t0 <= t1 and t0 > 0.0:
        return t0
    return np.inf


@nb.njit(cache=True)
def cast_ray(
    ox: float,
    oy: float,
    oz: float,
    dx: float,
    dy: float,
    dz: float,
    max_range: float,
    grid: GridArgs,
) -> float:
    """Distance along the unit direction d from o to the first surface, or 0.0 past max_range."""
    boxes, origin_x, origin_y, cell_m, nx, ny, cell_start, cell_items = grid
    best = np.inf
    if dz < -1e-12 and oz > 0.0:
        best = -oz / dz  # ground plane z = 0
    t_end = min(best, max_range)
    # Clip the ray's 2D projection to the grid rectangle.
    gx1, gy1 = origin_x + nx * cell_m, origin_y + ny * cell_m
    t_in, t_out = _slab(ox, dx, origin_x, gx1, 0.0, t_end)
    t_in, t_out = _slab(oy, dy, origin_y, gy1, t_in, t_out)
    if t_in <= t_out and cell_items.shape[0] > 0:
        px, py = ox + t_in * dx, oy + t_in * dy
        ix, iy = entry_cell(px, py, origin_x, origin_y, cell_m, nx, ny)
        step_x = 1 if dx > 0 else -1
        step_y = 1 if dy > 0 else -1
        border_x, border_y = first_borders(ix, iy, dx, dy, origin_x, origin_y, cell_m)
        t_max_x, t_delta_x = _borders(ox, dx, border_x, cell_m)
        t_max_y, t_delta_y = _borders(oy, dy, border_y, cell_m)
        while True:
            cell = iy * nx + ix
            for j in range(cell_start[cell], cell_start[cell + 1]):
                t = _hit_box(boxes, cell_items[j], ox, oy, oz, dx, dy, dz)
                if t < best:
                    best = t
            t_leave = min(t_max_x, t_max_y)
            # A hit before this cell's exit cannot be beaten by boxes in later cells.
            if best <= t_leave or t_leave >= t_out:
                break
            ix, iy, t_max_x, t_max_y, inside = next_cell(
                ix, iy, t_max_x, t_max_y, step_x, step_y, t_delta_x, t_delta_y, nx, ny
            )
            if not inside:
                break
    if best > max_range:
        return 0.0
    return best


@nb.njit(cache=True, parallel=True)
def _cast_scans(
    poses: np.ndarray,
    beam_dirs: np.ndarray,
    mount: np.ndarray,
    max_range: float,
    grid: GridArgs,
) -> np.ndarray:
    n_scans, n_beams = poses.shape[0], beam_dirs.shape[0]
    out = np.empty((n_scans, n_beams), np.float64)
    for i in nb.prange(n_scans):
        c, s = np.cos(poses[i, 2]), np.sin(poses[i, 2])
        ox = poses[i, 0] + c * mount[0] - s * mount[1]
        oy = poses[i, 1] + s * mount[0] + c * mount[1]
        oz = mount[2]
        for b in range(n_beams):
            dx = c * beam_dirs[b, 0] - s * beam_dirs[b, 1]
            dy = s * beam_dirs[b, 0] + c * beam_dirs[b, 1]
            out[i, b] = cast_ray(ox, oy, oz, dx, dy, beam_dirs[b, 2], max_range, grid)
    return out


def beam_directions(angles: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """(B, 3) unit beam directions in the vehicle frame.

    ``angles``: (B,) beam angles in radians in the lidar frame, from its x towards its y
    axis; ``rotation``: (3, 3) lidar-to-vehicle rotation (Vehicle2Lidar R).
    """
    local = np.column_stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)])
    dirs = local @ np.asarray(rotation, dtype=np.float64).T
    return dirs / np.linalg.norm(dirs, axis=1, keepdims=True)


def cast_scans(
    grid: BoxGrid,
    poses: np.ndarray,
    beam_dirs: np.ndarray,
    mount: np.ndarray,
    max_range: float,
) -> np.ndarray:
    """(S, B) true ranges in metres (0.0 = nothing within ``max_range``).

    ``poses``: (S, 3) planar vehicle poses [x, y, yaw] in the world frame (m, rad), the
    vehicle origin on the ground; ``beam_dirs``: (B, 3) unit directions in the vehicle
    frame; ``mount``: (3,) lidar origin in the vehicle frame (Vehicle2Lidar T), metres.
    """
    poses = np.ascontiguousarray(poses, dtype=np.float64)
    beam_dirs = np.ascontiguousarray(beam_dirs, dtype=np.float64)
    mount = np.ascontiguousarray(mount, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] != 3:
        raise GeometryError(f"poses must be (S, 3), got {poses.shape}")
    if beam_dirs.ndim != 2 or beam_dirs.shape[1] != 3 or mount.shape != (3,):
        raise GeometryError("beam_dirs must be (B, 3) and mount (3,)")
    return _cast_scans(poses, beam_dirs, mount, float(max_range), grid.kernel_args())
