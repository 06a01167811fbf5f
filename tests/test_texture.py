from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from shared_paths import SHARED

from slam_core.calibration import CameraModel, Extrinsic
from slam_core.io.paramfiles import read_calibration
from slam_core.lidar import vehicle_to_world
from slam_core.texture import (
    NARROW_POINTS,
    CellWindow,
    RoadView,
    SourceRows,
    StereoRig,
    TextureMap,
    TextureParams,
    cell_window,
    decode_bayer,
    needs_rectification,
    road_points,
)
from slam_core.texture_stage import TextureBuilder
from slam_core.trajectory import Trajectory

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


def _pinhole_rig(f: float = 700.0, b: float = 0.5, height_m: float = 1.5) -> StereoRig:
    """A level rig looking forward from ``height_m``: camera x right, y down, z forward."""
    k = np.array([[f, 0, 320.0], [0, f, 120.0], [0, 0, 1]])
    p = np.hstack([k, np.zeros((3, 1))])
    cam = CameraModel(640, 240, k, np.zeros(5), np.eye(3), p)
    cam_to_vehicle = np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    return StereoRig.from_calibration(
        cam, cam, b, Extrinsic(cam_to_vehicle, np.array([0.0, 0.0, height_m]))
    )


def test_road_view_rows_and_disparities_follow_the_geometry() -> None:
    """The ground z = 0 seen from 1.5 m: row v sees it at depth f h / (v - c_v). The view
    keeps the rows whose depths fall within the band and searches their disparities."""
    rig, params = _pinhole_rig(), TextureParams(z_min=-0.1, z_max=0.1, min_depth=3, max_depth=20)
    view = RoadView.build(rig, params, rectified=False)
    # Depth 20 m at z_max = 0.1: v = 120 + 700 * 1.4 / 20 = 169; the bottom row sees 7.6 m.
    margin = params.sgbm.block_size // 2 + 1
    assert view.row0 == 169 - margin and view.row1 == 240
    d_far, d_near = 700 * 0.5 / 20, 700 * 0.5 / (700 * 1.4 / 119.0)
    assert view.min_disparity == int(np.floor(d_far))
    assert view.min_disparity + view.num_disparities > d_near
    assert view.num_disparities % 16 == 0 and view.num_disparities <= 64


def test_back_projection_inverts_projection() -> None:
    """Disparities of the ground plane give back points on it, where the pixels see it."""
    rig = _pinhole_rig()
    params = TextureParams(z_min=-0.2, z_max=0.2, min_depth=2, max_depth=30)
    view = RoadView.build(rig, params, rectified=False)
    v = np.arange(view.row0, view.row1)[:, None] * np.ones((1, 640))
    with np.errstate(divide="ignore"):
        depth = np.where(v > 120, 700.0 * 1.5 / (v - 120), np.inf)
    disp16 = np.where(np.isfinite(depth), np.rint(16 * 700 * 0.5 / depth), 0).astype(np.int16)
    index, points = view.road_points(disp16)
    assert index.size > 0.5 * disp16.size
    assert np.abs(points[:, 2]).max() < 0.2
    rows, cols = np.divmod(index, 640)
    depth_q = 16 * 700 * 0.5 / disp16.ravel()[index]
    np.testing.assert_allclose(points[:, 0], depth_q)  # x forward = camera depth
    np.testing.assert_allclose(points[:, 1], -(cols - 320.0) * depth_q / 700.0)
    none = view.road_points(np.zeros_like(disp16))[0]
    assert none.size == 0


def test_the_kernel_sums_the_cells_the_numpy_path_gives(
    rig: StereoRig, real_pair: tuple[np.ndarray, np.ndarray]
) -> None:
    """The fused kernel and the plain-numpy path (points, world, ``cell_window``) agree to
    the bit on a real pair, for a pose anywhere."""
    view = RoadView.build(rig, TextureParams(), rectified=True)
    bgr, disp16 = view.match(*real_pair, rig)
    for pose in (np.array([0.0, 0.0, 0.0]), np.array([-1234.5, 678.9, -2.5])):
        window = view.cell_window(disp16, bgr, pose)
        index, points = view.road_points(disp16)
        ref = cell_window(
            vehicle_to_world(points[:, :2], pose), bgr.reshape(-1, 3)[index, ::-1], 0.1
        )
        assert ref is not None and window.points == index.size > 10000
        assert (window.i0, window.j0) == (ref.i0, ref.j0)
        assert np.array_equal(window.counts, ref.counts) and np.array_equal(window.sums, ref.sums)


def _prepared_plainly(
    view: RoadView, rig: StereoRig, left_raw: np.ndarray, right_raw: np.ndarray
) -> list[np.ndarray]:
    """What :meth:`RoadView.prepare` gives, the plain way: whole images demosaiced, three
    remaps with the rig's maps, then the scale."""
    left = cv2.cvtColor(left_raw, cv2.COLOR_BAYER_BG2BGR)
    grays = [cv2.cvtColor(x, cv2.COLOR_BAYER_BG2GRAY) for x in (left_raw, right_raw)]
    r0, r1, m = view.row0, view.row1, rig.maps
    out = [left, *grays]
    if view.rectified:
        out = [
            cv2.remap(x, m[2 * k][r0:r1], m[2 * k + 1][r0:r1], cv2.INTER_LINEAR)
            for x, k in zip(out, (0, 0, 1), strict=True)
        ]
    else:
        out = [x[r0:r1] for x in out]
    if view.scale > 1:
        size = (view.rays.shape[2], view.rays.shape[1])
        out = [cv2.resize(x, size, interpolation=cv2.INTER_AREA) for x in out]
    return out


@pytest.mark.parametrize(
    ("rectified", "scale", "pad_rows"),
    [(True, 1, 0), (True, 2, 0), (False, 1, 0), (False, 2, 0), (True, 1, 2)],
)
def test_prepare_from_the_rows_it_reads_gives_the_whole_images_pixels(
    rig: StereoRig,
    real_pair: tuple[np.ndarray, np.ndarray],
    rectified: bool,
    scale: int,
    pad_rows: int,
) -> None:
    """Demosaicing only the rows the grid reads, and the left grey remapped in the colour's
    fourth channel, give the pixels of whole images remapped one by one; an image of
    another size than the calibration's is read whole."""
    view = RoadView.build(rig, TextureParams(match_scale=scale), rectified=rectified)
    cut = view.sources
    assert cut.left > 0 and cut.right > 0 and cut.left % 2 == cut.right % 2 == 0
    rng = np.random.default_rng(scale)
    pairs = [real_pair, tuple(rng.integers(0, 256, real_pair[0].shape, np.uint8) for _ in "lr")]
    for left_raw, right_raw in pairs:
        if pad_rows:
            left_raw, right_raw = (
                np.pad(x, ((0, pad_rows), (0, 0))) for x in (left_raw, right_raw)
            )
        ours = view.prepare(left_raw, right_raw, rig)
        for got, want in zip(ours, _prepared_plainly(view, rig, left_raw, right_raw), strict=True):
            assert np.array_equal(got, want)
    whole = SourceRows.whole(rig, view.row0, view.row1, rectified)
    assert (whole.left, whole.right) == (0, 0)


def test_a_pair_with_a_damaged_image_is_skipped_by_name(
    rig: StereoRig, real_pair: tuple[np.ndarray, np.ndarray], tmp_path: Path
) -> None:
    """The two images of a pair are read at once; a damaged one skips its pair with the
    error naming it (the left one when both are), and the other pairs are placed."""
    good = [tmp_path / "left.png", tmp_path / "right.png"]
    for path, image in zip(good, real_pair, strict=True):
        cv2.imwrite(str(path), image)
    bad = tmp_path / "bad.png"
    bad.write_bytes(good[1].read_bytes()[:5000])
    pairs = [(10, *good), (20, good[0], bad), (30, bad, bad), (40, *good)]
    trajectory = Trajectory(np.array([0, 50], np.int64), np.zeros((2, 3)))
    builder = TextureBuilder(pairs, rig, trajectory, TextureParams(rectify=True))
    assert builder.run(3) == 3 and builder.run() == 1
    assert builder.processed == 4 and len(builder.skipped) == 2
    assert all(str(bad) in message for message in builder.skipped)
    one = TextureBuilder(pairs[:1], rig, trajectory, TextureParams(rectify=True))
    one.run()
    assert builder.points == 2 * one.points > 10000


def test_parts_merged_in_any_order_equal_one_map() -> None:
    """Integer colours sum exactly, so parts added in any order give the same bytes."""
    rng = np.random.default_rng(4)
    xy = rng.uniform(-40, 40, (3000, 2))
    rgb = rng.integers(0, 256, (3000, 3)).astype(np.float64)
    whole = TextureMap(0.1, tile_cells=16)
    whole.add(xy, rgb)
    parts = [TextureMap(0.1, tile_cells=16) for _ in range(3)]
    for i, part in enumerate(parts):
        part.add(xy[i::3], rgb[i::3])
    for order in ([0, 1, 2], [2, 0, 1]):
        merged = TextureMap(0.1, tile_cells=16)
        for i in order:
            merged.merge(parts[i])
        a, b = merged.state_dict(), whole.state_dict()
        assert all(np.array_equal(a[k], b[k]) for k in a)


def test_integer_windows_keep_narrow_tiles_until_they_could_overflow() -> None:
    """Tiles made by the kernel's integer windows are uint32 / int32 and equal to the wide
    sums; a float window, or a tile's points reaching ``NARROW_POINTS``, widens the tile
    first, so no sum wraps around."""
    rng = np.random.default_rng(9)
    narrow, wide = TextureMap(0.1, tile_cells=16), TextureMap(0.1, tile_cells=16)
    for _ in range(5):
        counts = rng.integers(0, 4, (20, 30)).astype(np.int32)
        sums = (counts[..., None] * rng.integers(0, 256, (20, 30, 3))).astype(np.uint32)
        i0, j0 = (int(x) for x in rng.integers(-40, 40, 2))
        narrow.add_window(CellWindow(i0, j0, sums, counts))
        wide.add_window(CellWindow(i0, j0, sums.astype(float), counts.astype(np.int64)))
    assert {a.dtype for a in narrow.sums.values()} == {np.dtype(np.uint32)}
    assert {a.dtype for a in wide.sums.values()} == {np.dtype(np.float64)}
    a, b = narrow.state_dict(), wide.state_dict()
    assert all(np.array_equal(a[k], b[k]) and a[k].dtype == b[k].dtype for k in a)
    for got, want in zip(narrow.mean_image(), wide.mean_image(), strict=True):
        assert np.array_equal(got, want)
    # One cell near the limit: the next window widens its tile before adding.
    full = TextureMap(0.1, tile_cells=16)
    big = NARROW_POINTS - 10
    full.add_window(CellWindow(0, 0, np.full((1, 1, 3), 255 * big, np.uint32),
                               np.full((1, 1), big, np.int32)))  # fmt: skip
    assert full.sums[(0, 0)].dtype == np.uint32
    full.add_window(CellWindow(0, 0, np.full((1, 1, 3), 255 * 20, np.uint32),
                               np.full((1, 1), 20, np.int32)))  # fmt: skip
    assert full.sums[(0, 0)].dtype == np.float64
    assert full.sums[(0, 0)][0, 0] == 255 * (big + 20) > 2**32
    assert full.counts[(0, 0)][0] == big + 20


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


def test_state_keeps_only_covered_cells_and_reads_the_dense_form() -> None:
    """A part's checkpoint holds its covered cells, not whole tiles; the dense per-tile
    form of earlier checkpoints still loads to the same map."""
    rng = np.random.default_rng(6)
    tex = TextureMap(0.1, tile_cells=64)
    tex.add(rng.uniform(0, 30, (2000, 2)), rng.integers(0, 256, (2000, 3)).astype(np.float64))
    state = tex.state_dict()
    assert state["texture_cells"].size == tex.cells_covered() < 0.5 * 64 * 64 * len(tex.counts)
    keys = sorted(tex.counts)
    dense = {
        "texture_resolution": np.array(0.1),
        "texture_tile": np.array(64),
        "texture_keys": np.array(keys),
        "texture_sums": np.array([tex.sums[k] for k in keys]),
        "texture_counts": np.array([tex.counts[k] for k in keys]),
    }
    for loaded in (TextureMap.from_state_dict(state), TextureMap.from_state_dict(dense)):
        assert sorted(loaded.counts) == keys
        for k in keys:
            assert np.array_equal(loaded.counts[k], tex.counts[k])
            assert np.array_equal(loaded.sums[k], tex.sums[k])
