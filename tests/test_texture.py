from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from shared_paths import SHARED

from slam_core.io.paramfiles import read_calibration
from slam_core.texture import (
    StereoRig,
    TextureMap,
    TextureParams,
    decode_bayer,
    disparity_to_points,
    needs_rectification,
    road_points,
)

SAMPLE = SHARED / "data" / "kaist" / "stereo_sample"


@pytest.fixture(scope="module")
def rig(real_param_dir: Path) -> StereoRig:
    cal = read_calibration(real_param_dir)
    assert cal.left_camera and cal.right_camera and cal.stereo_baseline_m and cal.vehicle_to_stereo
    return StereoRig.from_calibration(
        cal.left_camera, cal.right_camera, cal.stereo_baseline_m, cal.vehicle_to_stereo
    )


@pytest.fixture(scope="module")
def real_pair() -> tuple[np.ndarray, np.ndarray]:
    left = cv2.imread(str(SAMPLE / "left.png"), cv2.IMREAD_UNCHANGED)
    right = cv2.imread(str(SAMPLE / "right.png"), cv2.IMREAD_UNCHANGED)
    assert left.shape == (560, 1280) and left.dtype == np.uint8
    return left, right


def test_real_pair_needs_rectification(
    rig: StereoRig, real_pair: tuple[np.ndarray, np.ndarray]
) -> None:
    left, right = (decode_bayer(x) for x in real_pair)
    assert needs_rectification(rig, left, right)


def test_real_road_lies_on_the_vehicle_ground_plane(
    rig: StereoRig, real_pair: tuple[np.ndarray, np.ndarray]
) -> None:
    """Stated tolerance: the road 6-15 m ahead within the lane (|y| < 3 m) has a median
    height within 5 cm of z = 0, and 80 % of its points lie within 15 cm of it."""
    wide = TextureParams(z_min=-2.0, z_max=2.0)  # no road band: test the geometry itself
    res = road_points(*real_pair, rig, wide, rectify=True)
    p = res.points_vehicle
    ahead = (p[:, 0] > 6) & (p[:, 0] < 15) & (np.abs(p[:, 1]) < 3)
    assert ahead.sum() > 5000
    z = p[ahead, 2]
    assert abs(np.median(z)) < 0.05
    assert np.mean(np.abs(z) < 0.15) > 0.8


def test_back_projection_inverts_projection() -> None:
    f, cu, cv_, b = 700.0, 640.0, 280.0, 0.5
    proj = np.array([[f, 0, cu, 0], [0, f, cv_, 0], [0, 0, 1, 0.0]])
    depth = np.full((20, 30), 10.0)
    depth[5:, :] = 5.0
    disp = (f * b / depth).astype(np.float32)
    pts, index = disparity_to_points(disp, proj, b, 1.0, 50.0)
    v, u = np.divmod(index, 30)
    assert np.allclose(pts[:, 2], depth.ravel())
    assert np.allclose(f * pts[:, 0] / pts[:, 2] + cu, u) and np.allclose(
        f * pts[:, 1] / pts[:, 2] + cv_, v
    )
    none, _ = disparity_to_points(disp, proj, b, 1.0, 7.0)
    assert none.shape[0] == 15 * 30  # the 10 m rows are beyond max depth


def test_texture_is_a_running_mean_not_an_overwrite() -> None:
    tex = TextureMap(0.5, tile_cells=4)
    xy = np.array([[0.1, 0.1], [0.2, 0.3], [3.0, -2.2]])
    tex.add(xy[:2], np.array([[255.0, 0, 0], [0.0, 0, 255]]))
    tex.add(xy[2:], np.array([[10.0, 20, 30]]))
    tex.add(xy[:1], np.array([[0.0, 255, 0]]))
    image, mask, origin = tex.mean_image()
    assert tex.cells_covered() == 2 and mask.sum() == 2
    # cell (0, 0) -> column 0 - i0; row counted from the top (north up)
    i0, j0, i1, j1 = tex.extent_cells()
    row, col = (j1 - 1) - 0, 0 - i0
    assert image[row, col].tolist() == [85, 85, 85]
    assert origin == (i0 * 0.5, j0 * 0.5)
    again = TextureMap.from_state_dict(tex.state_dict())
    assert np.array_equal(again.mean_image()[0], image)
