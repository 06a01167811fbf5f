"""Stereo images of the generated city, as the calibrated rig on the car would record them.

Geometry. ``Vehicle2Stereo`` places the LEFT camera (raw, unrectified axes: x right,
y down, z forward) in the vehicle frame: p_vehicle = R_vs p_left + T_vs. The two
rectified cameras share one orientation, R_left^T in left-camera axes (p_rect = R p_cam,
the YAMLs' rectification matrices), and the right one sits ``baseline`` metres along the
rectified x axis, as its projection matrix (P[0, 3] = -f b) states. Each RAW pixel (u, v)
of a camera is undistorted with that camera's K, D, R and P (``cv2.undistortPoints``)
to its rectified pixel (u', v'), whose ray is R_left^T K_P^-1 [u', v', 1] in left-camera
axes. So rectifying the written raw images with the YAML files (``texture.StereoRig``)
gives rows with exact epipolar geometry, and back-projection with P and the baseline
lands on the rendered surfaces.

Rendering. One ray per pixel, cast (numba, parallel over rows) against the ground plane
z = 0 and the city's boxes through raycast's box grid (``trace``: the traversal of
``raycast.cast_ray``, also naming the box hit), up to a maximum distance; sky beyond.
The ground is ``groundtex.ground_rgb`` box-filtered over the pixel's ground footprint;
boxes are buildings (facade colour, window grid, roof), parked cars (body, glass band,
dark sills), poles and trees (trunk and crown), shaded by a fixed sun per face
orientation only, so both cameras see identical surface colours (what SGBM needs). A
small per-pixel sensor noise is hashed from the frame's seed. Output is RGB;
``bayer_bg`` mosaics it into the one-channel raw image the real camera writes.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numba as nb
import numpy as np

from slam_core.calibration import Calibration, CameraModel
from slam_core.errors import GeometryError, ParameterError
from slam_core.synth.groundtex import (
    GroundArgs,
    GroundLayout,
    band,
    ground_rgb,
    hash3,
    periodic_band,
    unit,
    value_noise,
)
from slam_core.synth.raycast import BoxGrid, GridArgs, entry_cell, first_borders, narrow, next_cell
from slam_core.synth.world import BUILDING, PARKED_CAR, POLE, TREE, City

# Sun direction (world frame, towards the sun): azimuth 0.8 rad from +x, elevation 0.6 rad.
SUN = np.array([np.cos(0.6) * np.cos(0.8), np.cos(0.6) * np.sin(0.8), np.sin(0.6)])
_SKY_HORIZON = (196.0, 204.0, 216.0)
_SKY_ZENITH = (112.0, 150.0, 204.0)
_FACADE_RGB = np.array(
    [[170, 165, 155], [190, 180, 160], [150, 95, 80], [120, 125, 135], [200, 190, 175],
     [95, 110, 130], [175, 150, 120], [140, 140, 140]],
    dtype=np.float64,
)  # fmt: skip
_CAR_RGB = np.array(
    [[230, 230, 230], [30, 30, 32], [150, 150, 155], [160, 30, 30], [40, 60, 120],
     [200, 200, 195], [90, 90, 95]],
    dtype=np.float64,
)  # fmt: skip


@dataclass(frozen=True)
class SceneLook:
    """Appearance of a city: its ground pattern and one colour scheme per box.

    ``box_rgb`` (K, 3) base colour (RGB 0..255) of each box of ``City.boxes``;
    ``window_rgb`` (K, 3) the colour of its windows; ``box_pattern`` (K, 4)
    [floor height m, window pitch m, window width fraction, window height fraction]
    (buildings only); ``kinds`` (K,) int8 as ``City.kinds``.
    """

    ground: GroundLayout
    box_rgb: np.ndarray
    window_rgb: np.ndarray
    box_pattern: np.ndarray
    kinds: np.ndarray


def draw_look(rng: np.random.Generator, city: City, sidewalk_m: float) -> SceneLook:
    """A random appearance for ``city``: ground seed, facade and car colours, windows.

    The number of draws depends only on the city, so the look of a world does not move
    when e.g. the image rate changes.
    """
    k = city.boxes.shape[0]
    seed = int(rng.integers(0, 2**31))
    facade = _FACADE_RGB[rng.integers(0, len(_FACADE_RGB), k)] * rng.uniform(0.85, 1.1, (k, 1))
    car = _CAR_RGB[rng.integers(0, len(_CAR_RGB), k)]
    window = np.column_stack(
        [rng.uniform(40, 70, k), rng.uniform(50, 80, k), rng.uniform(65, 105, k)]
    )
    pattern = np.column_stack(
        [
            rng.uniform(3.0, 3.8, k),  # floor height
            rng.uniform(2.2, 4.0, k),  # window pitch along the facade
            rng.uniform(0.35, 0.7, k),  # window width / pitch
            rng.uniform(0.4, 0.6, k),  # window height / floor
        ]
    )
    is_car = city.kinds == PARKED_CAR
    colour = np.where(is_car[:, None], car, facade)
    colour[city.kinds == POLE] = (112.0, 114.0, 120.0)
    # Trees: a bark-brown trunk (standing on the ground) under a green crown.
    tree = city.kinds == TREE
    colour[tree] = (70.0, 112.0, 52.0)
    colour[tree & (city.boxes[:, 6] == 0.0)] = (92.0, 70.0, 52.0)
    return SceneLook(
        ground=GroundLayout.from_city(city, sidewalk_m, seed),
        box_rgb=np.ascontiguousarray(np.clip(colour, 0, 255)),
        window_rgb=np.ascontiguousarray(window),
        box_pattern=np.ascontiguousarray(pattern),
        kinds=np.ascontiguousarray(city.kinds.astype(np.int8)),
    )


@dataclass(frozen=True)
class StereoRays:
    """Per-pixel viewing rays of the rig, fixed to the vehicle.

    ``directions`` (2, H * W, 3) float64 unit rays of the raw pixels (row-major, left
    then right camera) in the vehicle frame; ``origins`` (2, 3) the camera centres in the
    vehicle frame, metres; ``pixel_angle`` the angle of one rectified pixel (rad).
    """

    directions: np.ndarray
    origins: np.ndarray
    width: int
    height: int
    pixel_angle: float


def _rectified_rays(camera: CameraModel) -> np.ndarray:
    """(H * W, 3) rays of the raw pixels in the common rectified frame (not normalised)."""
    v, u = np.mgrid[0 : camera.height, 0 : camera.width].astype(np.float64)
    raw = np.column_stack([u.ravel(), v.ravel()]).reshape(-1, 1, 2)
    proj = np.asarray(camera.projection, dtype=np.float64)
    # Iterate to convergence: the default stops after 5 steps, off by a fraction of a
    # pixel towards the corners.
    rect = cv2.undistortPoints(
        raw,
        np.asarray(camera.camera_matrix, dtype=np.float64),
        np.asarray(camera.distortion, dtype=np.float64),
        R=np.asarray(camera.rectification, dtype=np.float64),
        P=proj[:, :3],
        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-9),
    ).reshape(-1, 2)
    fx, fy, cx, cy, skew = proj[0, 0], proj[1, 1], proj[0, 2], proj[1, 2], proj[0, 1]
    yn = (rect[:, 1] - cy) / fy
    xn = (rect[:, 0] - cx - skew * yn) / fx
    return np.column_stack([xn, yn, np.ones_like(xn)])


def stereo_rays(calibration: Calibration) -> StereoRays:
    """The rig's pixel rays from the calibration (cameras, Vehicle2Stereo, baseline)."""
    left, right = calibration.left_camera, calibration.right_camera
    mount, baseline = calibration.vehicle_to_stereo, calibration.stereo_baseline_m
    if left is None or right is None or mount is None or baseline is None:
        raise ParameterError("stereo rendering needs both cameras, Vehicle2Stereo and a baseline")
    if (left.width, left.height) != (right.width, right.height):
        raise ParameterError("the left and right cameras must have the same image size")
    r_left = np.asarray(left.rectification, dtype=np.float64)
    # Rectified frame -> left camera axes (R_left^T) -> vehicle (R_vs).
    to_vehicle = np.asarray(mount.rotation, dtype=np.float64) @ r_left.T
    dirs = np.stack([_rectified_rays(cam) @ to_vehicle.T for cam in (left, right)])
    dirs /= np.linalg.norm(dirs, axis=2, keepdims=True)
    origin_left = np.asarray(mount.translation, dtype=np.float64)
    origin_right = origin_left + to_vehicle @ np.array([baseline, 0.0, 0.0])
    return StereoRays(
        directions=np.ascontiguousarray(dirs),
        origins=np.stack([origin_left, origin_right]),
        width=left.width,
        height=left.height,
        pixel_angle=1.0 / float(left.projection[0, 0]),
    )


def cell_tops(grid: BoxGrid) -> np.ndarray:
    """(nx * ny,) float64 highest box top listed in each grid cell (0 for empty cells), m."""
    counts = np.diff(grid.cell_start)
    tops = np.zeros(grid.nx * grid.ny, np.float64)
    if grid.cell_items.size:
        owner = np.repeat(np.arange(grid.nx * grid.ny), counts)
        np.maximum.at(tops, owner, grid.boxes[grid.cell_items, 7])
    return tops


@nb.njit(cache=True, inline="always", error_model="numpy")
def _slab_inv(
    o: float, d: float, inv: float, lo: float, hi: float, t0: float, t1: float
) -> tuple[float, float]:
    # raycast._slab with the reciprocal of d given (a multiply instead of two divides).
    if abs(d) < 1e-12:
        if o < lo or o > hi:
            return 1.0, 0.0
        return t0, t1
    return narrow(t0, t1, (lo - o) * inv, (hi - o) * inv)


@nb.njit(cache=True, inline="always", error_model="numpy")
def _borders_inv(
    o: float, d: float, inv: float, border: float, cell_m: float
) -> tuple[float, float]:
    # raycast._borders with the reciprocal of d given.
    if abs(d) >= 1e-12:
        return (border - o) * inv, cell_m * abs(inv)
    return np.inf, np.inf


@nb.njit(cache=True, inline="always", error_model="numpy")
def _hit_box_inv(
    boxes: np.ndarray,
    k: int,
    ox: float,
    oy: float,
    oz: float,
    dx: float,
    dy: float,
    dz: float,
    idx: float,
    idy: float,
    idz: float,
) -> float:
    """``raycast._hit_box`` given the ray's reciprocal direction (reused for unrotated boxes)."""
    c, s = boxes[k, 4], boxes[k, 5]
    rx, ry = ox - boxes[k, 0], oy - boxes[k, 1]
    if s == 0.0 and c == 1.0:
        lx, ly, ldx, ldy, ilx, ily = rx, ry, dx, dy, idx, idy
    else:
        lx, ly = c * rx + s * ry, -s * rx + c * ry
        ldx, ldy = c * dx + s * dy, -s * dx + c * dy
        ilx = 1.0 / ldx if abs(ldx) >= 1e-12 else 0.0
        ily = 1.0 / ldy if abs(ldy) >= 1e-12 else 0.0
    t0, t1 = _slab_inv(lx, ldx, ilx, -boxes[k, 2], boxes[k, 2], 0.0, np.inf)
    t0, t1 = _slab_inv(ly, ldy, ily, -boxes[k, 3], boxes[k, 3], t0, t1)
    t0, t1 = _slab_inv(oz, dz, idz, boxes[k, 6], boxes[k, 7], t0, t1)
    if t0 <= t1 and t0 > 0.0:
        return t0
    return np.inf


@nb.njit(cache=True, inline="always", error_model="numpy")
def trace(
    ox: float,
    oy: float,
    oz: float,
    dx: float,
    dy: float,
    dz: float,
    max_distance: float,
    grid: GridArgs,
    tops: np.ndarray,
    start_x: int = -1,
    start_y: int = -1,
) -> tuple[float, int]:
    """First surface along the unit ray o + t d: (t, box index), (t, -1) for the ground
    plane z = 0, (0.0, -1) for nothing within ``max_distance``.

    The traversal of ``raycast.cast_ray`` over the same grid and box test, which also
    names the box hit, skips the boxes of cells the ray passes above (``tops``, from
    ``cell_tops``) and multiplies by reciprocals instead of dividing. ``start_x``,
    ``start_y``: the grid cell holding o when o is inside the grid (shared by all rays of
    a camera, so found once), else -1.
    """
    boxes, origin_x, origin_y, cell_m, nx, ny, cell_start, cell_items = grid
    idx = 1.0 / dx if abs(dx) >= 1e-12 else 0.0
    idy = 1.0 / dy if abs(dy) >= 1e-12 else 0.0
    idz = 1.0 / dz if abs(dz) >= 1e-12 else 0.0
    best, hit = np.inf, -1
    if dz < -1e-12:
        best = -oz * idz  # ground plane
    t_end = min(best, max_distance)
    if start_x >= 0:
        # Inside the grid: the traversal ends at t_end or where it leaves the grid.
        t_in, t_out, ix, iy = 0.0, t_end, start_x, start_y
    else:
        gx1, gy1 = origin_x + nx * cell_m, origin_y + ny * cell_m
        t_in, t_out = _slab_inv(ox, dx, idx, origin_x, gx1, 0.0, t_end)
        t_in, t_out = _slab_inv(oy, dy, idy, origin_y, gy1, t_in, t_out)
        px, py = ox + t_in * dx, oy + t_in * dy
        ix, iy = entry_cell(px, py, origin_x, origin_y, cell_m, nx, ny)
    if t_in <= t_out and cell_items.shape[0] > 0:
        step_x = 1 if dx > 0 else -1
        step_y = 1 if dy > 0 else -1
        border_x, border_y = first_borders(ix, iy, dx, dy, origin_x, origin_y, cell_m)
        t_max_x, t_delta_x = _borders_inv(ox, dx, idx, border_x, cell_m)
        t_max_y, t_delta_y = _borders_inv(oy, dy, idy, border_y, cell_m)
        t_cell = t_in
        while True:
            cell = iy * nx + ix
            t_leave = min(t_max_x, t_max_y)
            # Lowest height of the ray within this cell; above every box here: skip them.
            z_low = oz + dz * (t_cell if dz > 0 else min(t_leave, t_out))
            if z_low <= tops[cell]:
                for j in range(cell_start[cell], cell_start[cell + 1]):
                    k = cell_items[j]
                    t = _hit_box_inv(boxes, k, ox, oy, oz, dx, dy, dz, idx, idy, idz)
                    if t < best:
                        best, hit = t, k
            if best <= t_leave or t_leave >= t_out:
                break
            t_cell = t_leave
            ix, iy, t_max_x, t_max_y, inside = next_cell(
                ix, iy, t_max_x, t_max_y, step_x, step_y, t_delta_x, t_delta_y, nx, ny
            )
            if not inside:
                break
    if best > max_distance:
        return 0.0, -1
    return best, hit


@nb.njit(cache=True, error_model="numpy")
def _box_rgb(
    k: int,
    px: float,
    py: float,
    pz: float,
    footprint: float,
    boxes: np.ndarray,
    box_rgb: np.ndarray,
    window_rgb: np.ndarray,
    box_pattern: np.ndarray,
    kinds: np.ndarray,
    sun: np.ndarray,
    seed: int,
) -> tuple[float, float, float]:
    """Shaded colour of box k at its surface point (px, py, pz), world metres."""
    c, s = boxes[k, 4], boxes[k, 5]
    rx, ry = px - boxes[k, 0], py - boxes[k, 1]
    lx, ly = c * rx + s * ry, -s * rx + c * ry
    hx, hy = boxes[k, 2], boxes[k, 3]
    ex, ey, et = abs(abs(lx) - hx), abs(abs(ly) - hy), abs(boxes[k, 7] - pz)
    if et <= ex and et <= ey:
        light = 0.55 + 0.45 * sun[2]
        r, g, b = box_rgb[k, 0] * 0.8, box_rgb[k, 1] * 0.8, box_rgb[k, 2] * 0.8
        return r * light, g * light, b * light
    if ex <= ey:
        nlx, nly = (1.0 if lx > 0 else -1.0), 0.0
        along, width = ly + hy, 2.0 * hy
    else:
        nlx, nly = 0.0, (1.0 if ly > 0 else -1.0)
        along, width = lx + hx, 2.0 * hx
    nwx, nwy = c * nlx - s * nly, s * nlx + c * nly
    light = 0.5 + 0.5 * max(nwx * sun[0] + nwy * sun[1], 0.0)
    r, g, b = box_rgb[k, 0], box_rgb[k, 1], box_rgb[k, 2]
    kind = kinds[k]
    if kind == BUILDING:
        grime = 1.0 + 0.06 * value_noise(along + 37.0 * k, pz, 1.5, seed + 31)
        r, g, b = r * grime, g * grime, b * grime
        floor_h, pitch = box_pattern[k, 0], box_pattern[k, 1]
        ww, wh = box_pattern[k, 2], box_pattern[k, 3]
        # Windows on a grid, kept 0.6 m off the corners and above the ground floor sill.
        inside = band(along, 0.6, width - 0.6, footprint) * band(pz, 0.8, boxes[k, 7] - 0.5,
                                                                 footprint)  # fmt: skip
        if inside > 0.0:
            across = periodic_band(along - 0.6 - 0.5 * (1.0 - ww) * pitch, pitch, ww * pitch,
                                   footprint)  # fmt: skip
            up = periodic_band(pz - 0.3 * floor_h, floor_h, wh * floor_h, footprint)
            win = inside * across * up
            if win > 0.0:
                cell = hash3(int(np.floor(along / pitch)), int(np.floor(pz / floor_h)), seed + k)
                lit = 0.75 + 0.6 * unit(cell)
                r += (window_rgb[k, 0] * lit - r) * win
                g += (window_rgb[k, 1] * lit - g) * win
                b += (window_rgb[k, 2] * lit - b) * win
    elif kind == PARKED_CAR:
        glass = band(pz, 0.95, 1.38, footprint)
        sill = band(pz, 0.0, 0.45, footprint)
        r += (38.0 - r) * glass + (30.0 - r) * sill
        g += (42.0 - g) * glass + (30.0 - g) * sill
        b += (52.0 - b) * glass + (32.0 - b) * sill
    return r * light, g * light, b * light


@nb.njit(cache=True, parallel=True, error_model="numpy")
def _render(
    directions: np.ndarray,
    origins: np.ndarray,
    pose: np.ndarray,
    height: int,
    width: int,
    pixel_angle: float,
    max_distance: float,
    noise_std: float,
    noise_seed: int,
    grid: GridArgs,
    tops: np.ndarray,
    box_rgb: np.ndarray,
    window_rgb: np.ndarray,
    box_pattern: np.ndarray,
    kinds: np.ndarray,
    sun: np.ndarray,
    ground: GroundArgs,
) -> np.ndarray:
    boxes, origin_x, origin_y, cell_m, nx, ny, _, _ = grid
    ground_seed = ground[6]
    out = np.empty((2, height, width, 3), np.uint8)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    z_top = 0.0
    for k in range(boxes.shape[0]):
        z_top = max(z_top, boxes[k, 7])
    noise_scale = noise_std * np.sqrt(3.0) / 512.0  # 10-bit uniform in [-512, 512)
    for row in nb.prange(2 * height):
        cam, v = row // height, row % height
        ox = pose[0] + c * origins[cam, 0] - s * origins[cam, 1]
        oy = pose[1] + s * origins[cam, 0] + c * origins[cam, 1]
        oz = origins[cam, 2]
        start_x, start_y = -1, -1
        fx, fy = (ox - origin_x) / cell_m, (oy - origin_y) / cell_m
        if 0.0 <= fx < nx and 0.0 <= fy < ny:
            start_x, start_y = int(fx), int(fy)
        for u in range(width):
            p = v * width + u
            vx, vy, dz = directions[cam, p, 0], directions[cam, p, 1], directions[cam, p, 2]
            dx, dy = c * vx - s * vy, s * vx + c * vy
            limit = max_distance
            if dz > 1e-9:  # nothing is higher than the tallest box
                limit = min(limit, (z_top - oz) / dz)
            t, k = 0.0, -1
            if limit > 0.0:
                t, k = trace(ox, oy, oz, dx, dy, dz, limit, grid, tops, start_x, start_y)
            if t <= 0.0:
                if dz < 0.0:  # ground beyond the render distance: haze
                    r, g, b = _SKY_HORIZON
                else:
                    w = min(dz * 3.0, 1.0)
                    r = _SKY_HORIZON[0] + (_SKY_ZENITH[0] - _SKY_HORIZON[0]) * w
                    g = _SKY_HORIZON[1] + (_SKY_ZENITH[1] - _SKY_HORIZON[1]) * w
                    b = _SKY_HORIZON[2] + (_SKY_ZENITH[2] - _SKY_HORIZON[2]) * w
            else:
                px, py, pz = ox + t * dx, oy + t * dy, oz + t * dz
                if k < 0:
                    # Ground: average over the pixel's footprint (geometric mean of its
                    # across and along extents, t a and t a / |dz|).
                    footprint = t * pixel_angle / np.sqrt(max(-dz, 1e-3))
                    r, g, b, _ = ground_rgb(px, py, footprint, ground)
                else:
                    r, g, b = _box_rgb(k, px, py, pz, t * pixel_angle, boxes, box_rgb,
                                       window_rgb, box_pattern, kinds, sun,
                                       ground_seed)  # fmt: skip
            if noise_scale > 0.0:
                h = hash3(p, cam, noise_seed)
                r += ((h & 1023) - 512) * noise_scale
                g += (((h >> 10) & 1023) - 512) * noise_scale
                b += (((h >> 20) & 1023) - 512) * noise_scale
            out[cam, v, u, 0] = min(max(round(r), 0), 255)
            out[cam, v, u, 1] = min(max(round(g), 0), 255)
            out[cam, v, u, 2] = min(max(round(b), 0), 255)
    return out


def render_pair(
    rays: StereoRays,
    grid: BoxGrid,
    look: SceneLook,
    pose: np.ndarray,
    max_distance_m: float,
    noise_std: float = 0.0,
    noise_seed: int = 0,
) -> np.ndarray:
    """(2, H, W, 3) uint8 RGB images [left, right] seen from one vehicle pose.

    ``pose``: (3,) planar vehicle pose [x, y, yaw] in the world frame (m, rad), the
    vehicle origin on the ground; ``grid``: the city's boxes (``look`` must describe the
    same boxes); ``noise_std``: per-pixel sensor noise (8-bit levels), hashed from
    ``noise_seed`` (0 <= seed < 2**31).
    """
    pose = np.ascontiguousarray(pose, dtype=np.float64)
    if pose.shape != (3,) or not np.all(np.isfinite(pose)):
        raise GeometryError(f"pose must be a finite (3,) [x, y, yaw], got {pose.shape}")
    if look.box_rgb.shape[0] != grid.boxes.shape[0]:
        raise GeometryError("the scene look describes a different set of boxes")
    # Rows differ a lot in cost (sky vs. street): hand them out in small chunks so a
    # thread that the OS deschedules does not hold up the frame.
    with nb.parallel_chunksize(16):
        return _render(
            rays.directions, rays.origins, pose, rays.height, rays.width, rays.pixel_angle,
            float(max_distance_m), float(noise_std), int(noise_seed), grid.kernel_args(),
            cell_tops(grid), look.box_rgb, look.window_rgb, look.box_pattern, look.kinds, SUN,
            look.ground.kernel_args(),
        )  # fmt: skip


def bayer_bg(rgb: np.ndarray) -> np.ndarray:
    """(H, W) uint8 one-channel Bayer mosaic of an (H, W, 3) uint8 RGB image (H, W even)
    that ``cv2.cvtColor(raw, cv2.COLOR_BAYER_BG2BGR)`` decodes: OpenCV's "BG" code reads
    red at even rows and columns, green on the other diagonal, blue at odd rows and columns.
    """
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] % 2 or rgb.shape[1] % 2:
        raise GeometryError(f"need an (H, W, 3) image with even H and W, got {rgb.shape}")
    raw = np.empty(rgb.shape[:2], np.uint8)
    raw[0::2, 0::2] = rgb[0::2, 0::2, 0]
    raw[0::2, 1::2] = rgb[0::2, 1::2, 1]
    raw[1::2, 0::2] = rgb[1::2, 0::2, 1]
    raw[1::2, 1::2] = rgb[1::2, 1::2, 2]
    return raw
