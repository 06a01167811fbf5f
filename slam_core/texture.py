"""Texture map of the road from stereo: disparity, back-projection, and a running colour mean.

Per image pair (PAPER.md eq. 12-13, 48-51): decode the Bayer pattern, rectify with the
calibration's R and P (when the data calls for it), semi-global matching for disparity,
depth z = f b / d, pixels back-projected in the rectified left camera, rotated back to the
left camera, moved to the vehicle frame with ``Vehicle2Stereo`` and to the world with the
SLAM pose at the image's stamp. Points within a height band of the ground are the road;
their colours are averaged per cell (never overwritten), in tiles so memory follows the
area seen.

Only what can be road is computed. :class:`RoadView` finds from the calibration the image
rows that can see the height band within the depth band, and the disparities those depths
give, and keeps every pixel's ray in the vehicle frame; a pair then costs one matcher call
on those rows and a few array passes, and its colours are summed per texture cell in image
space (one ``bincount``, :func:`cell_window`) before the map is touched.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np
from numba import njit
from pydantic import BaseModel, ConfigDict, Field

from slam_core.calibration import CameraModel, Extrinsic
from slam_core.errors import GeometryError

SGBM_MODES = {
    "sgbm": cv2.STEREO_SGBM_MODE_SGBM,
    "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    "hh": cv2.STEREO_SGBM_MODE_HH,
}


class SgbmParams(BaseModel):
    """OpenCV StereoSGBM settings (P1 and P2 default to 8 and 32 x channels x block^2).

    ``min_disparity`` / ``num_disparities`` None: the range the depth band gives on the rows
    that see the road (:class:`RoadView`), so no disparity is searched that cannot be road.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    min_disparity: int | None = Field(None, ge=0, le=256)
    num_disparities: int | None = Field(None, ge=16, le=512, multiple_of=16)
    block_size: int = Field(5, ge=1, le=31)
    p1: int | None = Field(None, ge=0)
    p2: int | None = Field(None, ge=0)
    uniqueness_ratio: int = Field(10, ge=0, le=100)
    speckle_window_size: int = Field(100, ge=0)
    speckle_range: int = Field(2, ge=0)
    disp12_max_diff: int = Field(1, ge=-1)
    mode: Literal["sgbm", "3way", "hh"] = Field(
        "3way", description="OpenCV mode: 5 paths, 3-way (parallel), or full 8 paths"
    )


class TextureParams(BaseModel):
    """Everything the texture stage takes."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    enabled: bool = Field(True, description="build the texture map when the dataset has images")
    resolution: float = Field(0.1, gt=0.0, le=5.0, description="texture cell size in metres")
    rectify: bool | None = Field(
        None, description="rectify images first; None decides from the first pair"
    )
    z_min: float = Field(-0.25, description="road band, vehicle-frame height in metres")
    z_max: float = Field(0.25, description="road band, vehicle-frame height in metres")
    min_depth: float = Field(2.0, gt=0.0, description="nearest usable depth in metres")
    max_depth: float = Field(25.0, gt=0.0, description="farthest usable depth in metres")
    image_stride: int = Field(1, ge=1, description="use every n-th image pair")
    match_scale: Literal[1, 2] = Field(
        1, description="match (and colour) at full (1) or half (2) resolution"
    )
    sgbm: SgbmParams = SgbmParams()


def decode_bayer(raw: np.ndarray) -> np.ndarray:
    """(H, W) uint8 Bayer BG raw image to (H, W, 3) uint8 BGR."""
    if raw.ndim != 2:
        raise GeometryError(f"a Bayer image has one channel, got shape {raw.shape}")
    return cv2.cvtColor(raw, cv2.COLOR_BAYER_BG2BGR)


@dataclass(frozen=True)
class StereoRig:
    """The stereo calibration a texture stage needs, with rectification maps built once."""

    left: CameraModel
    right: CameraModel
    baseline_m: float
    vehicle_to_left: Extrinsic
    maps: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] = field(repr=False)

    @staticmethod
    def from_calibration(
        left: CameraModel, right: CameraModel, baseline_m: float, vehicle_to_left: Extrinsic
    ) -> StereoRig:
        size = (left.width, left.height)
        maps = []
        for cam in (left, right):
            m1, m2 = cv2.initUndistortRectifyMap(
                cam.camera_matrix,
                cam.distortion,
                cam.rectification,
                cam.projection[:, :3],
                size,
                cv2.CV_32FC1,
            )
            maps += [m1, m2]
        return StereoRig(
            left, right, baseline_m, vehicle_to_left, (maps[0], maps[1], maps[2], maps[3])
        )

    @property
    def focal(self) -> float:
        return float(self.left.projection[0, 0])

    def rectify(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.rectify_rows(left, right, 0, self.left.height)

    def rectify_rows(
        self, left: np.ndarray, right: np.ndarray, row0: int, row1: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Rows [row0, row1) of the rectified pair (the maps say where each comes from)."""
        m = self.maps
        return (
            cv2.remap(left, m[0][row0:row1], m[1][row0:row1], cv2.INTER_LINEAR),
            cv2.remap(right, m[2][row0:row1], m[3][row0:row1], cv2.INTER_LINEAR),
        )


def vertical_misalignment(left: np.ndarray, right: np.ndarray) -> float:
    """Median |dy| in pixels of ORB feature matches between two BGR images.

    A rectified pair has its matches on the same rows (~0 px); a raw pair from a rig that
    needs rectification does not. Returns inf when too few features match to say.
    """
    orb = cv2.ORB.create(2000)
    ka, da = orb.detectAndCompute(cv2.cvtColor(left, cv2.COLOR_BGR2GRAY), None)
    kb, db = orb.detectAndCompute(cv2.cvtColor(right, cv2.COLOR_BGR2GRAY), None)
    if da is None or db is None:
        return float("inf")
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(da, db)
    pa = np.array([ka[m.queryIdx].pt for m in matches]).reshape(-1, 2)
    pb = np.array([kb[m.trainIdx].pt for m in matches]).reshape(-1, 2)
    dx, dy = pa[:, 0] - pb[:, 0], pa[:, 1] - pb[:, 1]
    plausible = (dx >= 0) & (np.abs(dy) < 30)  # drops gross mismatches
    return float(np.median(np.abs(dy[plausible]))) if plausible.sum() >= 20 else float("inf")


def needs_rectification(rig: StereoRig, left: np.ndarray, right: np.ndarray) -> bool:
    """Whether rectifying this BGR pair brings its matches onto common rows."""
    raw = vertical_misalignment(left, right)
    rect = vertical_misalignment(*rig.rectify(left, right))
    return rect < raw


def _pixel_rays(
    projection: np.ndarray, to_vehicle: np.ndarray, u: np.ndarray, v: np.ndarray
) -> np.ndarray:
    """(3, len(v), len(u)) vehicle-frame offset per metre of depth of pixels (u, v)."""
    fu, fv, cu, cv_ = projection[0, 0], projection[1, 1], projection[0, 2], projection[1, 2]
    x = np.broadcast_to((u - cu) / fu, (v.size, u.size))
    y = np.broadcast_to(((v - cv_) / fv)[:, None], (v.size, u.size))
    return np.einsum("ij,jhw->ihw", to_vehicle, np.stack([x, y, np.ones_like(x)]))


def _band_depths(
    rays_z: np.ndarray, origin_z: float, z_lo: float, z_hi: float, d_lo: float, d_hi: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel, the depth interval [near, far] whose points lie in the height band and the
    depth band (empty where near > far). Height is origin_z + depth * ray_z."""
    with np.errstate(divide="ignore", invalid="ignore"):
        a = (z_lo - origin_z) / rays_z
        b = (z_hi - origin_z) / rays_z
    level = rays_z == 0  # a level ray: all depths or none
    inside = z_lo <= origin_z <= z_hi
    near = np.where(level, -np.inf if inside else np.inf, np.minimum(a, b))
    far = np.where(level, np.inf if inside else -np.inf, np.maximum(a, b))
    return np.maximum(near, d_lo), np.minimum(far, d_hi)


@dataclass(frozen=True)
class SourceRows:
    """The raw rows a matching grid reads: each image is demosaiced from row ``left`` /
    ``right`` down, and ``maps`` (float32, the grid's rows of the rig's rectification
    maps, rows counted from those first rows) rectify what was demosaiced.

    OpenCV's Bayer demosaic reads a 3x3 neighbourhood, so an image cut at an even row
    gives the whole image's pixels from its second row on: the cut is one row above the
    first row a bilinear remap reads (or the grid's first row, unrectified), rounded down
    to even to keep the Bayer pattern. ``shape`` is the raw images' (H, W): an image of
    another size is read whole.
    """

    left: int
    right: int
    shape: tuple[int, int]
    maps: tuple[np.ndarray, ...]

    @staticmethod
    def build(rig: StereoRig, row0: int, row1: int, rectified: bool) -> SourceRows:
        if not rectified or row1 <= row0:
            first = [row0, row0]
        else:
            first = [int(np.floor(rig.maps[k][row0:row1].min())) for k in (1, 3)]
        left, right = (max(0, (f - 1) // 2 * 2) for f in first)
        return SourceRows._cut(rig, row0, row1, rectified, left, right)

    @staticmethod
    def whole(rig: StereoRig, row0: int, row1: int, rectified: bool) -> SourceRows:
        """Whole images: the rig's maps as they are."""
        return SourceRows._cut(rig, row0, row1, rectified, 0, 0)

    @staticmethod
    def _cut(
        rig: StereoRig, row0: int, row1: int, rectified: bool, left: int, right: int
    ) -> SourceRows:
        maps: tuple[np.ndarray, ...] = ()
        if rectified:
            m = [x[row0:row1] for x in rig.maps]
            # y - cut is exact in float32 (y >= cut >= 0), so the remap reads the same pixels.
            maps = (m[0], m[1] - np.float32(left), m[2], m[3] - np.float32(right))
        return SourceRows(left, right, (rig.left.height, rig.left.width), maps)


@dataclass(frozen=True)
class RoadView:
    """What of the rectified left image can see the road: rows, disparities, pixel rays.

    Built once per rig and settings. The matching grid is rows ``[row0, row1)`` of the
    rectified image, reduced by ``scale`` (1 full, 2 half resolution). ``rays`` (3, h, w)
    float32 is each grid pixel's vehicle-frame offset per metre of depth: its point is
    ``origin + depth * ray`` with ``depth = focal_baseline / disparity`` (grid pixels).
    ``sources``: the raw rows the grid reads (:class:`SourceRows`).
    """

    row0: int
    row1: int
    scale: int
    min_disparity: int
    num_disparities: int
    focal_baseline: float
    origin: np.ndarray = field(repr=False)
    rays: np.ndarray = field(repr=False)
    rectified: bool
    params: TextureParams
    sources: SourceRows = field(repr=False)

    @staticmethod
    def build(rig: StereoRig, params: TextureParams, rectified: bool) -> RoadView:
        proj = np.asarray(rig.left.projection, dtype=np.float64)
        ext = rig.vehicle_to_left
        # Rectified camera -> left camera (p_cam = R^T p_rect) -> vehicle.
        rot = ext.rotation @ rig.left.rectification.T if rectified else ext.rotation
        origin = np.asarray(ext.translation, dtype=np.float64)
        h, w = rig.left.height, rig.left.width
        full = _pixel_rays(proj, rot, np.arange(w, dtype=np.float64), np.arange(h, dtype=float))
        near, far = _band_depths(
            full[2], origin[2], params.z_min, params.z_max, params.min_depth, params.max_depth
        )
        seen = near <= far
        s, sgbm = params.match_scale, params.sgbm
        fb = float(proj[0, 0]) * rig.baseline_m / s
        rows = np.flatnonzero(seen.any(axis=1))
        if rows.size == 0:  # the camera cannot see the band: no pair yields a point
            return RoadView(0, 0, s, 0, 16, fb, origin, np.zeros((3, 0, 0), np.float32),
                            rectified, params, SourceRows.whole(rig, 0, 0, rectified))  # fmt: skip
        margin = (sgbm.block_size // 2 + 1) * s  # context for the matcher's window
        row0 = max(0, int(rows[0]) - margin)
        row1 = min(h, int(rows[-1]) + 1 + margin)
        row1 -= (row1 - row0) % s
        d_lo = fb / float(far[seen].max())
        d_hi = fb / float(near[seen].min())
        min_d = math.floor(d_lo) if sgbm.min_disparity is None else sgbm.min_disparity
        num_d = sgbm.num_disparities
        if num_d is None:
            num_d = 16 * math.ceil((math.ceil(d_hi) + 1 - min_d) / 16)
        # Grid pixel centres in full-resolution coordinates.
        u = s * np.arange(w // s, dtype=np.float64) + (s - 1) / 2
        v = row0 + s * np.arange((row1 - row0) // s, dtype=np.float64) + (s - 1) / 2
        rays = _pixel_rays(proj, rot, u, v).astype(np.float32)
        sources = SourceRows.build(rig, row0, row1, rectified)
        return RoadView(row0, row1, s, min_d, num_d, fb, origin, rays, rectified, params, sources)

    @property
    def empty(self) -> bool:
        return self.row1 <= self.row0

    def matcher(self) -> cv2.StereoSGBM:
        p = self.params.sgbm
        block = p.block_size
        return cv2.StereoSGBM.create(
            minDisparity=self.min_disparity,
            numDisparities=self.num_disparities,
            blockSize=block,
            P1=p.p1 if p.p1 is not None else 8 * block * block,
            P2=p.p2 if p.p2 is not None else 32 * block * block,
            disp12MaxDiff=p.disp12_max_diff,
            uniquenessRatio=p.uniqueness_ratio,
            speckleWindowSize=p.speckle_window_size,
            speckleRange=p.speckle_range,
            mode=SGBM_MODES[p.mode],
        )

    def prepare(
        self, left_raw: np.ndarray, right_raw: np.ndarray, rig: StereoRig
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What the matcher takes from a raw pair: (h, w, 3) uint8 BGR of the left grid (a
        view of BGRA: its channels are 4 bytes apart) and the (h, w) grey grids of both
        images (demosaiced, rectified, scaled).

        Only the Bayer rows the grid reads are demosaiced (:class:`SourceRows`), and the
        left image's grey rides in the fourth channel of its colour: OpenCV remaps four
        channels in less than half the time of three (bench/RESULTS.md, session 9). Each
        channel is interpolated on its own, so the pixels are those of separate remaps."""
        if left_raw.ndim != 2 or right_raw.ndim != 2:
            raise GeometryError(f"Bayer images have one channel: {left_raw.shape}")
        src = self.sources
        if left_raw.shape != src.shape or right_raw.shape != src.shape:
            src = SourceRows.whole(rig, self.row0, self.row1, self.rectified)
        left_raw, right_raw = left_raw[src.left :], right_raw[src.right :]
        left = cv2.cvtColor(left_raw, cv2.COLOR_BAYER_BG2BGRA)
        gray_left = cv2.cvtColor(left_raw, cv2.COLOR_BAYER_BG2GRAY)
        gray_right = cv2.cvtColor(right_raw, cv2.COLOR_BAYER_BG2GRAY)
        if self.rectified:
            m = src.maps
            cv2.insertChannel(gray_left, left, 3)
            left = cv2.remap(left, m[0], m[1], cv2.INTER_LINEAR)
            gray_left = cv2.extractChannel(left, 3)
            gray_right = cv2.remap(gray_right, m[2], m[3], cv2.INTER_LINEAR)
        else:
            r0, r1 = self.row0, self.row1
            left, gray_left = (
                left[r0 - src.left : r1 - src.left],
                gray_left[r0 - src.left : r1 - src.left],
            )
            gray_right = gray_right[r0 - src.right : r1 - src.right]
        if self.scale > 1:
            size = (self.rays.shape[2], self.rays.shape[1])
            left = cv2.resize(left, size, interpolation=cv2.INTER_AREA)
            gray_left, gray_right = (
                cv2.resize(g, size, interpolation=cv2.INTER_AREA) for g in (gray_left, gray_right)
            )
        return left[:, :, :3], gray_left, gray_right

    def match(
        self, left_raw: np.ndarray, right_raw: np.ndarray, rig: StereoRig
    ) -> tuple[np.ndarray, np.ndarray]:
        """(h, w, 3) uint8 BGR of the left grid and its (h, w) int16 disparity (1/16 px)."""
        left, gray_left, gray_right = self.prepare(left_raw, right_raw, rig)
        return left, self.matcher().compute(gray_left, gray_right)

    def road_points(self, disp16: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat grid indices of the pixels whose point is road (in both bands) and their
        (N, 3) vehicle-frame points (x forward, y left, z up, metres). The plain-numpy
        form of what :meth:`cell_window` does in one kernel."""
        p = self.params
        # The depth band as a disparity band, on the integers the matcher returns.
        fb16, lo, hi = self.disparity_limits()[:3]
        flat = disp16.ravel()
        index = np.flatnonzero((flat >= lo) & (flat <= hi))
        depth = fb16 / flat[index]
        rays = self.rays.reshape(3, -1)
        o = self.origin
        height = o[2] + depth * rays[2, index].astype(np.float64)
        road = (height >= p.z_min) & (height <= p.z_max)
        index, depth = index[road], depth[road]
        points = np.column_stack(
            [
                o[0] + depth * rays[0, index].astype(np.float64),
                o[1] + depth * rays[1, index].astype(np.float64),
                height[road],
            ]
        )
        return index, points

    def disparity_limits(self) -> np.ndarray:
        """[16 f b, lowest and highest disparity of the depth band (1/16 px), z_min, z_max]."""
        p = self.params
        fb16 = 16.0 * self.focal_baseline
        lo = max(math.ceil(fb16 / p.max_depth), 1)
        return np.array([fb16, lo, math.floor(fb16 / p.min_depth), p.z_min, p.z_max])

    def cell_window(self, disp16: np.ndarray, bgr: np.ndarray, pose: np.ndarray) -> CellWindow:
        """The road pixels' colours summed per texture cell, placed with ``pose`` (3,)
        [x, y, yaw]: :meth:`road_points` and :func:`cell_window` fused in one kernel."""
        if disp16.size >= NARROW_POINTS:  # the kernel's uint32 sums could overflow
            raise GeometryError(f"a matching grid of {disp16.shape} is too large")
        i0, j0, sums, counts = _road_window(
            disp16, self.rays, self.origin, bgr, np.asarray(pose, dtype=np.float64),
            self.disparity_limits(), self.params.resolution,
        )  # fmt: skip
        return CellWindow(i0, j0, sums, counts)


@njit(cache=True, nogil=True)
def _road_window(
    disp16: np.ndarray,
    rays: np.ndarray,
    origin: np.ndarray,
    bgr: np.ndarray,
    pose: np.ndarray,
    limits: np.ndarray,
    resolution: float,
) -> tuple[int, int, np.ndarray, np.ndarray]:
    """The road pixels of one pair summed per texture cell, in two passes over the grid.

    ``disp16`` (h, w) int16 disparity in 1/16 px, ``rays`` (3, h, w) float32, ``origin``
    (3,) vehicle-frame camera centre, ``bgr`` (h, w, 3) uint8, ``pose`` (3,) [x, y, yaw],
    ``limits`` [16 f b, lowest and highest disparity (1/16 px) of the depth band, z_min,
    z_max]. Returns (i0, j0, sums (H, W, 3) uint32 RGB, counts (H, W) int32) as
    :class:`CellWindow` (exact while the grid has fewer than ``NARROW_POINTS`` pixels).
    ``bgr`` may have any strides (the prepared grid is a view of BGRA): the first pass
    copies each road pixel's colour, so no contiguous copy of the image is made.
    """
    h, w = disp16.shape
    fb16, z_lo, z_hi = limits[0], limits[3], limits[4]
    d_lo, d_hi = int(limits[1]), int(limits[2])
    c, s = np.cos(pose[2]), np.sin(pose[2])
    # Depth per disparity in the band: the same float64 quotient, once per value, not per pixel.
    depth_of = np.empty(max(d_hi - d_lo + 1, 0))
    for d in range(d_lo, d_hi + 1):
        depth_of[d - d_lo] = fb16 / d
    rgb = np.empty((h * w, 3), np.uint8)  # the road pixels' colours, in grid order
    ci = np.empty(h * w, np.int32)
    cj = np.empty(h * w, np.int32)
    n = 0
    i0 = j0 = np.int32(2**31 - 1)
    i1 = j1 = np.int32(-(2**31))
    for v in range(h):
        for u in range(w):
            d = disp16[v, u]
            if d < d_lo or d > d_hi:
                continue
            depth = depth_of[d - d_lo]  # float64 throughout, as the numpy reference computes
            z = origin[2] + depth * np.float64(rays[2, v, u])
            if z < z_lo or z > z_hi:
                continue
            x = origin[0] + depth * np.float64(rays[0, v, u])
            y = origin[1] + depth * np.float64(rays[1, v, u])
            a = np.int32(math.floor((pose[0] + c * x - s * y) / resolution))
            b = np.int32(math.floor((pose[1] + s * x + c * y) / resolution))
            ci[n], cj[n] = a, b
            rgb[n, 0], rgb[n, 1], rgb[n, 2] = bgr[v, u, 2], bgr[v, u, 1], bgr[v, u, 0]
            i0, i1, j0, j1 = min(i0, a), max(i1, a), min(j0, b), max(j1, b)
            n += 1
    if n == 0:
        return 0, 0, np.zeros((0, 0, 3), np.uint32), np.zeros((0, 0), np.int32)
    sums = np.zeros((i1 - i0 + 1, j1 - j0 + 1, 3), np.uint32)
    counts = np.zeros((i1 - i0 + 1, j1 - j0 + 1), np.int32)
    for k in range(n):
        a, b = ci[k] - i0, cj[k] - j0
        counts[a, b] += 1
        sums[a, b, 0] += rgb[k, 0]
        sums[a, b, 1] += rgb[k, 1]
        sums[a, b, 2] += rgb[k, 2]
    return int(i0), int(j0), sums, counts


@dataclass(frozen=True)
class CellWindow:
    """Colour sums and counts of a block of texture cells: cells [i0, i0 + h) x [j0, j0 + w).

    ``sums`` (h, w, 3) RGB sums (of integers 0..255, so exact and order-free): uint32 from
    the kernel (:meth:`RoadView.cell_window`), float64 from :func:`cell_window`;
    ``counts`` (h, w) int32 or int64.
    """

    i0: int
    j0: int
    sums: np.ndarray
    counts: np.ndarray

    @property
    def points(self) -> int:
        return int(self.counts.sum())


def cell_window(world_xy: np.ndarray, rgb: np.ndarray, resolution: float) -> CellWindow | None:
    """Sum (N, 3) RGB colours of (N, 2) world points (metres) per ``resolution`` cell over
    the block the points cover: one ``bincount`` for the colours, one for the counts."""
    if world_xy.shape[0] == 0:
        return None
    cells = np.floor(world_xy / resolution).astype(np.int64)
    lo = cells.min(axis=0)
    h, w = (cells.max(axis=0) - lo + 1).tolist()
    flat = (cells[:, 0] - lo[0]) * w + (cells[:, 1] - lo[1])
    counts = np.bincount(flat, minlength=h * w).reshape(h, w)
    channel = (3 * flat)[:, None] + np.arange(3)
    sums = np.bincount(channel.ravel(), weights=rgb.ravel().astype(np.float64), minlength=3 * h * w)
    return CellWindow(int(lo[0]), int(lo[1]), sums.reshape(h, w, 3), counts)


# A tile's uint32 sums are exact while it holds fewer points than this (each adds at most
# 255 per channel); its int32 counts too.
NARROW_POINTS = 2**32 // 255


class TextureMap:
    """Running mean of colour per cell, stored in square tiles created as points arrive.

    Cells are ``resolution`` metres; cell (i, j) covers x in [i r, (i + 1) r) and y in
    [j r, (j + 1) r). Each tile keeps per-cell colour sums (RGB) and counts: uint32 and
    int32 while they are exact (a tile made by integer windows, under ``NARROW_POINTS``
    points, or merged, :meth:`merge`), else float64 and int64. A new tile's pages are
    touched first as points arrive, and the narrow form halves that cost (bench/RESULTS.md,
    session 9) as well as the memory.
    """

    def __init__(self, resolution: float, tile_cells: int = 256) -> None:
        if resolution <= 0:
            raise GeometryError(f"texture resolution must be positive, got {resolution}")
        self.resolution = resolution
        self.tile = tile_cells
        self.sums: dict[tuple[int, int], np.ndarray] = {}
        self.counts: dict[tuple[int, int], np.ndarray] = {}
        self._points: dict[tuple[int, int], int] = {}  # points in a narrow tile, once known

    def add(self, world_xy: np.ndarray, rgb: np.ndarray) -> None:
        """Add (N, 2) world points in metres with their (N, 3) RGB colours (0..255)."""
        window = cell_window(world_xy, rgb, self.resolution)
        if window is not None:
            self.add_window(window)

    def add_window(self, window: CellWindow) -> None:
        """Add a block of cell sums and counts into the tiles it overlaps."""
        integer = window.sums.dtype.kind in "iu"
        t = self.tile
        h, w = window.counts.shape
        for ti in range(window.i0 // t, (window.i0 + h - 1) // t + 1):
            for tj in range(window.j0 // t, (window.j0 + w - 1) // t + 1):
                a0, b0 = max(window.i0, ti * t), max(window.j0, tj * t)
                a1, b1 = min(window.i0 + h, (ti + 1) * t), min(window.j0 + w, (tj + 1) * t)
                src = np.s_[a0 - window.i0 : a1 - window.i0, b0 - window.j0 : b1 - window.j0]
                counts = window.counts[src]
                points = int(counts.sum())
                if points == 0:
                    continue  # tiles exist only where points arrived
                dst = np.s_[a0 - ti * t : a1 - ti * t, b0 - tj * t : b1 - tj * t]
                self._tile(ti, tj, points, integer)[dst] += counts
                self._tile_sums(ti, tj)[dst] += window.sums[src]

    def _tile(self, ti: int, tj: int, points: int, integer: bool) -> np.ndarray:
        """The (t, t) counts of a tile about to take ``points`` more points, made or widened
        so its sums stay exact: narrow only for integer colours and while under
        ``NARROW_POINTS`` points in all."""
        key = (ti, tj)
        if key not in self.counts:
            narrow = integer and points < NARROW_POINTS
            self.sums[key] = np.zeros((self.tile * self.tile, 3), np.uint32 if narrow else float)
            self.counts[key] = np.zeros(self.tile * self.tile, np.int32 if narrow else np.int64)
            if narrow:
                self._points[key] = points
        elif self.counts[key].dtype != np.int64:
            total = self._points.pop(key, None)
            if total is None:  # merged narrow
                total = int(self.counts[key].sum())
            if integer and total + points < NARROW_POINTS:
                self._points[key] = total + points
            else:
                self.sums[key] = self.sums[key].astype(np.float64)
                self.counts[key] = self.counts[key].astype(np.int64)
        return self.counts[key].reshape(self.tile, self.tile)

    def _tile_counts(self, ti: int, tj: int) -> np.ndarray:
        """A tile's (t, t) counts in the wide form (float64 sums, int64 counts)."""
        return self._tile(ti, tj, 0, integer=False)

    def _tile_sums(self, ti: int, tj: int) -> np.ndarray:
        return self.sums[(ti, tj)].reshape(self.tile, self.tile, 3)

    def merge(self, other: TextureMap) -> None:
        """Add another map's sums and counts (same resolution and tiles).

        Merged tiles are kept as uint32 sums and int32 counts where every value fits (the
        sums are integers, so exactly): half the memory of a whole drive's texture, which
        the render stage merges from its parts.
        """
        if (other.resolution, other.tile) != (self.resolution, self.tile):
            raise GeometryError("texture maps of different cells cannot be merged")
        for key in sorted(other.counts):
            counts = other.counts[key].astype(np.int64)
            sums = other.sums[key].astype(np.float64)
            if key in self.counts:
                counts += self.counts[key]
                sums += self.sums[key]
            self.counts[key], self.sums[key] = _narrowed(counts, sums)
            self._points.pop(key, None)

    def cells_covered(self) -> int:
        return int(sum(int((c > 0).sum()) for c in self.counts.values()))

    def extent_cells(self) -> tuple[int, int, int, int]:
        """(i0, j0, i1, j1): the half-open cell range holding every tile."""
        keys = np.array(list(self.sums.keys()))
        lo = keys.min(axis=0) * self.tile
        hi = (keys.max(axis=0) + 1) * self.tile
        return int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1])

    def mean_image(self) -> tuple[np.ndarray, np.ndarray, tuple[float, float]]:
        """(H, W, 3) uint8 mean RGB with rows = +y down the image (north up), (H, W) bool
        coverage mask, and the world (x, y) of the image's lower-left cell corner."""
        if not self.sums:
            return np.zeros((0, 0, 3), np.uint8), np.zeros((0, 0), bool), (0.0, 0.0)
        i0, j0, i1, j1 = self.extent_cells()
        # Tile by tile into uint8, straight into the image's layout: a city's texture has
        # tens of millions of cells, whose float sums (or a transposed copy) at once would
        # take gigabytes.
        image = np.zeros((j1 - j0, i1 - i0, 3), np.uint8)
        covered = np.zeros((j1 - j0, i1 - i0), bool)
        t = self.tile
        for (ti, tj), s in self.sums.items():
            # Cell (i, j) is image pixel (row j1 - 1 - j, col i - i0): the tile's axes swap
            # and its j runs up the image.
            a, b = j1 - (tj + 1) * t, ti * t - i0
            counts = self.counts[(ti, tj)].reshape(t, t)
            seen = counts > 0
            tile = np.zeros((t, t, 3))
            tile[seen] = s.reshape(t, t, 3)[seen] / counts[seen, None]
            mean = np.clip(np.rint(tile), 0, 255).astype(np.uint8)
            image[a : a + t, b : b + t] = np.transpose(mean, (1, 0, 2))[::-1]
            covered[a : a + t, b : b + t] = seen.T[::-1]
        return image, covered, (i0 * self.resolution, j0 * self.resolution)

    def state_dict(self) -> dict[str, np.ndarray]:
        """The covered cells only (a part of a drive touches a few percent of its tiles'
        cells: dense tiles made each fan-out part's checkpoint tens of MB): per tile in
        key order, ``texture_offsets`` [t, t + 1) indexes ``texture_cells`` (flat cell in
        the tile), ``texture_counts`` and ``texture_sums`` (RGB)."""
        keys = sorted(self.counts)
        cells = [np.flatnonzero(self.counts[k]) for k in keys]
        offsets = np.zeros(len(keys) + 1, dtype=np.int64)
        offsets[1:] = np.cumsum([c.size for c in cells])
        counts = [np.zeros(0, np.int64)] + [
            self.counts[k][c] for k, c in zip(keys, cells, strict=True)
        ]
        sums = [np.zeros((0, 3))] + [self.sums[k][c] for k, c in zip(keys, cells, strict=True)]
        return {
            "texture_resolution": np.array(self.resolution),
            "texture_tile": np.array(self.tile),
            "texture_keys": np.array(keys, dtype=np.int64).reshape(-1, 2),
            "texture_offsets": offsets,
            "texture_cells": np.concatenate([np.zeros(0, np.int64), *cells]).astype(np.int32),
            "texture_counts": np.concatenate(counts),
            "texture_sums": np.concatenate(sums),
        }

    @staticmethod
    def from_state_dict(state: dict[str, np.ndarray]) -> TextureMap:
        """A map from :meth:`state_dict` (also the dense per-tile form written before)."""
        tex = TextureMap(float(state["texture_resolution"]), int(state["texture_tile"]))
        keys = [(int(k[0]), int(k[1])) for k in state["texture_keys"]]
        if "texture_offsets" not in state:  # dense tiles
            for key, s, c in zip(keys, state["texture_sums"], state["texture_counts"], strict=True):
                tex.sums[key] = s.copy()
                tex.counts[key] = c.copy()
            return tex
        offsets, cells = state["texture_offsets"], state["texture_cells"]
        for t, key in enumerate(keys):
            span = slice(int(offsets[t]), int(offsets[t + 1]))
            tex._tile_counts(*key)  # allocates the tile
            tex.counts[key][cells[span]] = state["texture_counts"][span]
            tex.sums[key][cells[span]] = state["texture_sums"][span]
        return tex


def _narrowed(counts: np.ndarray, sums: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A tile's (t * t,) int64 counts and (t * t, 3) float64 sums as int32 and uint32 when
    every value fits and the sums are whole numbers (no value changes), else unchanged."""
    fits = (
        counts.max() < 2**31
        and sums.min() >= 0
        and sums.max() < 2**32
        and bool(np.all(sums == np.rint(sums)))
    )
    return (counts.astype(np.int32), sums.astype(np.uint32)) if fits else (counts, sums)


@dataclass(frozen=True)
class PairResult:
    """Road points of one image pair: (N, 3) vehicle-frame metres and (N, 3) RGB colours."""

    points_vehicle: np.ndarray
    rgb: np.ndarray
    valid_disparity_fraction: float


def road_points(
    left_raw: np.ndarray,
    right_raw: np.ndarray,
    rig: StereoRig,
    params: TextureParams,
    rectify: bool,
) -> PairResult:
    """Road-surface points and colours of one raw Bayer pair (the view built for it)."""
    view = RoadView.build(rig, params, rectify)
    if view.empty:
        return PairResult(np.zeros((0, 3)), np.zeros((0, 3)), 0.0)
    bgr, disp16 = view.match(left_raw, right_raw, rig)
    index, points = view.road_points(disp16)
    rgb = bgr.reshape(-1, 3)[index, ::-1].astype(np.float64)
    return PairResult(points, rgb, float((disp16 > 0).mean()))
