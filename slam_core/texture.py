"""Texture map of the road from stereo: disparity, back-projection, and a running colour mean.

Per image pair (PAPER.md eq. 12-13, 48-51): decode the Bayer pattern, rectify with the
calibration's R and P (when the data calls for it), semi-global matching for disparity,
depth z = f b / d, pixels back-projected in the rectified left camera, rotated back to the
left camera, moved to the vehicle frame with ``Vehicle2Stereo`` and to the world with the
SLAM pose at the image's stamp. Points within a height band of the ground are the road;
their colours are averaged per cell (never overwritten), in tiles so memory follows the
area seen.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from slam_core.calibration import CameraModel, Extrinsic
from slam_core.errors import GeometryError


class SgbmParams(BaseModel):
    """OpenCV StereoSGBM settings (P1 and P2 default to 8 and 32 x channels x block^2)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    min_disparity: int = Field(0, ge=0, le=256)
    num_disparities: int = Field(128, ge=16, le=512, multiple_of=16)
    block_size: int = Field(5, ge=1, le=31)
    p1: int | None = Field(None, ge=0)
    p2: int | None = Field(None, ge=0)
    uniqueness_ratio: int = Field(10, ge=0, le=100)
    speckle_window_size: int = Field(100, ge=0)
    speckle_range: int = Field(2, ge=0)
    disp12_max_diff: int = Field(1, ge=-1)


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
        m = self.maps
        return (
            cv2.remap(left, m[0], m[1], cv2.INTER_LINEAR),
            cv2.remap(right, m[2], m[3], cv2.INTER_LINEAR),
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


def disparity(left_gray: np.ndarray, right_gray: np.ndarray, params: SgbmParams) -> np.ndarray:
    """(H, W) float32 disparity in pixels by semi-global matching; <= 0 where invalid."""
    block = params.block_size
    matcher = cv2.StereoSGBM.create(
        minDisparity=params.min_disparity,
        numDisparities=params.num_disparities,
        blockSize=block,
        P1=params.p1 if params.p1 is not None else 8 * block * block,
        P2=params.p2 if params.p2 is not None else 32 * block * block,
        disp12MaxDiff=params.disp12_max_diff,
        uniquenessRatio=params.uniqueness_ratio,
        speckleWindowSize=params.speckle_window_size,
        speckleRange=params.speckle_range,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    return matcher.compute(left_gray, right_gray).astype(np.float32) / 16.0


def disparity_to_points(
    disp: np.ndarray, projection: np.ndarray, baseline_m: float, min_depth: float, max_depth: float
) -> tuple[np.ndarray, np.ndarray]:
    """Back-project valid disparities: (N, 3) points in the rectified left camera frame
    (x right, y down, z forward, metres) and their (N,) flat pixel indices.

    z = f b / d, x = (u - c_u) z / f_u, y = (v - c_v) z / f_v (PAPER.md eq. 49-51).
    """
    fu, fv, cu, cv_ = projection[0, 0], projection[1, 1], projection[0, 2], projection[1, 2]
    with np.errstate(divide="ignore"):
        depth = np.where(disp > 0, fu * baseline_m / disp, np.inf)
    index = np.flatnonzero((depth >= min_depth) & (depth <= max_depth))
    z = depth.ravel()[index]
    v, u = np.divmod(index, disp.shape[1])
    points = np.column_stack([(u - cu) * z / fu, (v - cv_) * z / fv, z])
    return points, index


def camera_to_vehicle(points_rect: np.ndarray, rig: StereoRig, rectified: bool) -> np.ndarray:
    """(N, 3) rectified-camera points to the vehicle frame (x forward, y left, z up)."""
    # Rectification rotated the camera by R: p_rect = R p_cam, so p_cam = R^T p_rect.
    cam = points_rect @ rig.left.rectification if rectified else points_rect
    return rig.vehicle_to_left.apply(cam)


class TextureMap:
    """Running mean of colour per cell, stored in square tiles created as points arrive.

    Cells are ``resolution`` metres; cell (i, j) covers x in [i r, (i + 1) r) and y in
    [j r, (j + 1) r). Each tile keeps per-cell colour sums (RGB, float64) and counts.
    """

    def __init__(self, resolution: float, tile_cells: int = 256) -> None:
        if resolution <= 0:
            raise GeometryError(f"texture resolution must be positive, got {resolution}")
        self.resolution = resolution
        self.tile = tile_cells
        self.sums: dict[tuple[int, int], np.ndarray] = {}
        self.counts: dict[tuple[int, int], np.ndarray] = {}

    def add(self, world_xy: np.ndarray, rgb: np.ndarray) -> None:
        """Add (N, 2) world points in metres with their (N, 3) RGB colours (0..255)."""
        if world_xy.shape[0] == 0:
            return
        cells = np.floor(world_xy / self.resolution).astype(np.int64)
        tiles = np.floor_divide(cells, self.tile)
        local = cells - tiles * self.tile
        flat_tile = tiles[:, 0] * (1 << 32) + tiles[:, 1]
        order = np.argsort(flat_tile, kind="stable")
        bounds = np.flatnonzero(np.diff(flat_tile[order])) + 1
        for chunk in np.split(order, bounds):
            key = (int(tiles[chunk[0], 0]), int(tiles[chunk[0], 1]))
            if key not in self.sums:
                self.sums[key] = np.zeros((self.tile * self.tile, 3))
                self.counts[key] = np.zeros(self.tile * self.tile, dtype=np.int64)
            idx = local[chunk, 0] * self.tile + local[chunk, 1]
            n = self.tile * self.tile
            self.counts[key] += np.bincount(idx, minlength=n)
            for c in range(3):
                self.sums[key][:, c] += np.bincount(idx, weights=rgb[chunk, c], minlength=n)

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
        sums = np.zeros((i1 - i0, j1 - j0, 3))
        counts = np.zeros((i1 - i0, j1 - j0))
        t = self.tile
        for (ti, tj), s in self.sums.items():
            a, b = ti * t - i0, tj * t - j0
            sums[a : a + t, b : b + t] = s.reshape(t, t, 3)
            counts[a : a + t, b : b + t] = self.counts[(ti, tj)].reshape(t, t)
        covered = counts > 0
        mean = np.zeros_like(sums)
        mean[covered] = sums[covered] / counts[covered, None]
        # Array index (i = x, j = y) to image (row = -y, col = x).
        image = np.transpose(mean, (1, 0, 2))[::-1]
        mask = covered.T[::-1]
        return (
            np.clip(np.rint(image), 0, 255).astype(np.uint8),
            mask,
            (i0 * self.resolution, j0 * self.resolution),
        )

    def state_dict(self) -> dict[str, np.ndarray]:
        keys = sorted(self.sums)
        return {
            "texture_resolution": np.array(self.resolution),
            "texture_tile": np.array(self.tile),
            "texture_keys": np.array(keys, dtype=np.int64).reshape(-1, 2),
            "texture_sums": np.array([self.sums[k] for k in keys]).reshape(
                -1, self.tile * self.tile, 3
            ),
            "texture_counts": np.array([self.counts[k] for k in keys]).reshape(
                -1, self.tile * self.tile
            ),
        }

    @staticmethod
    def from_state_dict(state: dict[str, np.ndarray]) -> TextureMap:
        tex = TextureMap(float(state["texture_resolution"]), int(state["texture_tile"]))
        for key, s, c in zip(
            state["texture_keys"], state["texture_sums"], state["texture_counts"], strict=True
        ):
            tex.sums[(int(key[0]), int(key[1]))] = s.copy()
            tex.counts[(int(key[0]), int(key[1]))] = c.copy()
        return tex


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
    """Road-surface points and colours of one raw Bayer pair."""
    left, right = decode_bayer(left_raw), decode_bayer(right_raw)
    if rectify:
        left, right = rig.rectify(left, right)
    disp = disparity(
        cv2.cvtColor(left, cv2.COLOR_BGR2GRAY), cv2.cvtColor(right, cv2.COLOR_BGR2GRAY), params.sgbm
    )
    points, index = disparity_to_points(
        disp, rig.left.projection, rig.baseline_m, params.min_depth, params.max_depth
    )
    vehicle = camera_to_vehicle(points, rig, rectify)
    road = (vehicle[:, 2] >= params.z_min) & (vehicle[:, 2] <= params.z_max)
    bgr = left.reshape(-1, 3)[index[road]]
    return PairResult(vehicle[road], bgr[:, ::-1].astype(np.float64), float((disp > 0).mean()))
