"""Stereo images of the generator: Bayer format, rectified epipolar geometry, road points
recovered by the texture stage where the renderer put the ground, truth raster, and
reproducibility (the sensor files do not move when images are switched on)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from slam_core.io.dataset import open_dataset
from slam_core.io.paramfiles import read_calibration
from slam_core.synth import SynthConfig, build_scene, generate_drive
from slam_core.synth.config import STEREO_RENDER_FIELDS
from slam_core.synth.generate import scene_look
from slam_core.synth.groundtex import (
    ROAD,
    GroundLayout,
    ground_colour,
    ground_kind,
    read_ground_truth,
)
from slam_core.synth.stereo import bayer_bg, stereo_rays
from slam_core.texture import (
    StereoRig,
    TextureParams,
    decode_bayer,
    road_points,
    vertical_misalignment,
)

SEED, SECONDS = 4, 3.0
TRUTH_FILES = (
    "ground_truth_texture.npy",
    "ground_truth_road_mask.npy",
    "ground_truth_texture.json",
)


@pytest.fixture(scope="module")
def stereo_drive(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("stereo")
    return out, generate_drive(out, SECONDS, seed=SEED, config=SynthConfig(stereo_images=True))


def _read(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert image is not None, path
    return np.asarray(image)


def _pairs(out: Path) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(file name, left raw, right raw) of every pair, in stamp order."""
    folder = out / "stereo_images"
    names = sorted(p.name for p in (folder / "stereo_left").iterdir())
    return [
        (name, _read(folder / "stereo_left" / name), _read(folder / "stereo_right" / name))
        for name in names
    ]


def _rig(out: Path) -> StereoRig:
    cal = read_calibration(out / "param")  # the files as written, as a user would read them
    assert cal.left_camera and cal.right_camera and cal.stereo_baseline_m
    assert cal.vehicle_to_stereo is not None
    return StereoRig.from_calibration(
        cal.left_camera, cal.right_camera, cal.stereo_baseline_m, cal.vehicle_to_stereo
    )


def test_bayer_mosaic_round_trips_through_opencv_bg_decoding() -> None:
    rng = np.random.default_rng(0)
    # Flat colour patches (8 x 8 px): demosaicing is exact away from patch borders.
    patches = rng.integers(0, 256, (6, 10, 3), dtype=np.uint8)
    rgb = np.repeat(np.repeat(patches, 8, axis=0), 8, axis=1)
    raw = bayer_bg(rgb)
    assert raw.shape == rgb.shape[:2] and raw.dtype == np.uint8
    assert raw[0, 0] == rgb[0, 0, 0] and raw[1, 1] == rgb[1, 1, 2]  # R at (0, 0), B at (1, 1)
    back = cv2.cvtColor(raw, cv2.COLOR_BAYER_BG2BGR)[:, :, ::-1]
    inner = np.zeros(rgb.shape[:2], bool)
    for r in range(6):
        for c in range(10):
            inner[r * 8 + 2 : r * 8 + 6, c * 8 + 2 : c * 8 + 6] = True
    np.testing.assert_array_equal(back[inner], rgb[inner])


def test_drive_writes_bayer_pairs_named_by_stamp(stereo_drive: tuple[Path, dict]) -> None:
    out, report = stereo_drive
    pairs = _pairs(out)
    right = sorted(p.name for p in (out / "stereo_images" / "stereo_right").iterdir())
    assert [name for name, _, _ in pairs] == right
    assert len(pairs) == report["counts"]["stereo_pairs"] >= 2
    stamps = np.array([int(name.removesuffix(".png")) for name, _, _ in pairs], dtype=np.int64)
    assert all(len(name) == 19 + 4 for name, _, _ in pairs)
    assert np.allclose(np.diff(stamps) / 1e9, 1.0, atol=0.05)  # 1 Hz with 2 % jitter
    for _, left, right_img in pairs:
        assert left.shape == right_img.shape == (560, 1280) and left.dtype == np.uint8
    ds = open_dataset(out)
    assert len(ds.images) == len(pairs)
    encoder_t = ds.encoder_t
    assert encoder_t[0] <= stamps[0] and stamps[-1] <= encoder_t[-1]


def test_rectified_pair_has_matches_on_the_same_rows(stereo_drive: tuple[Path, dict]) -> None:
    out, _ = stereo_drive
    rig = _rig(out)
    _, left_raw, right_raw = _pairs(out)[-1]
    left, right = decode_bayer(left_raw), decode_bayer(right_raw)
    assert vertical_misalignment(*rig.rectify(left, right)) < 1.0
    # The raw pair is not rectified: its rows differ by several pixels, as on the real car.
    assert vertical_misalignment(left, right) > 3.0


def test_texture_stage_recovers_the_rendered_ground(stereo_drive: tuple[Path, dict]) -> None:
    """Stated tolerance: road points 5-20 m ahead have a median height within 3 cm of the
    vehicle ground plane and 90 % within 10 cm; their colours match ``ground_colour`` at
    their world position to a median of 8 levels (noise, demosaicing, resampling)."""
    out, _ = stereo_drive
    rig = _rig(out)
    ds = open_dataset(out)
    assert ds.ground_truth is not None
    layout = GroundLayout.from_json(
        json.loads((out / "ground_truth_texture.json").read_text())["ground"]
    )
    name, left_raw, right_raw = _pairs(out)[-1]
    wide = road_points(left_raw, right_raw, rig, TextureParams(z_min=-2, z_max=2), rectify=True)
    p = wide.points_vehicle
    ahead = (p[:, 0] > 5) & (p[:, 0] < 20) & (np.abs(p[:, 1]) < 4)
    assert ahead.sum() > 20000
    assert abs(np.median(p[ahead, 2])) < 0.03
    assert np.mean(np.abs(p[ahead, 2]) < 0.1) > 0.9

    road = road_points(left_raw, right_raw, rig, TextureParams(), rectify=True)
    x, y, yaw = ds.ground_truth.interpolate(np.array([int(name.removesuffix(".png"))]))[0]
    q = road.points_vehicle
    c, s = np.cos(yaw), np.sin(yaw)
    world = np.column_stack([x + c * q[:, 0] - s * q[:, 1], y + s * q[:, 0] + c * q[:, 1]])
    error = np.abs(road.rgb - ground_colour(world, layout)).mean(axis=1)
    assert np.median(error) < 8.0
    assert np.mean(ground_kind(world, layout) == ROAD) > 0.8


def test_pixel_rays_reproject_onto_their_raw_pixels() -> None:
    """Each raw pixel's ray, taken back into its camera and through K and D with
    cv2.projectPoints, lands on that pixel (to 0.01 px): the rendering inverts the
    distortion and rectification the YAML files describe."""
    cal = SynthConfig().nominal_calibration()
    rays = stereo_rays(cal)
    assert cal.vehicle_to_stereo is not None and cal.left_camera and cal.right_camera
    assert cal.stereo_baseline_m is not None
    # Vehicle -> rectified frame. The file's 6-digit R is orthonormal only to ~1e-5: invert.
    to_rect = np.linalg.inv(cal.vehicle_to_stereo.rotation @ cal.left_camera.rectification.T)
    index = np.random.default_rng(1).integers(0, rays.width * rays.height, 2000)
    index[:4] = [0, rays.width - 1, rays.width * (rays.height - 1), rays.width * rays.height - 1]
    v, u = np.divmod(index, rays.width)
    for cam, camera in enumerate((cal.left_camera, cal.right_camera)):
        rect = rays.directions[cam, index] @ to_rect.T
        own = rect @ camera.rectification  # rectified -> this camera's raw axes (R^T)
        projected, _ = cv2.projectPoints(
            own, np.zeros(3), np.zeros(3), camera.camera_matrix, camera.distortion
        )
        err = np.abs(projected.reshape(-1, 2) - np.column_stack([u, v]))
        assert err.max() < 0.01, cam
    # The right camera sits one baseline along the rectified x axis.
    shift = to_rect @ (rays.origins[1] - rays.origins[0])
    np.testing.assert_allclose(shift, [cal.stereo_baseline_m, 0.0, 0.0], atol=1e-12)


def test_truth_raster_is_the_ground_colour_of_its_cells(stereo_drive: tuple[Path, dict]) -> None:
    out, _ = stereo_drive
    meta = json.loads((out / "ground_truth_texture.json").read_text())
    rgb = np.load(out / "ground_truth_texture.npy")
    road = np.load(out / "ground_truth_road_mask.npy")
    layout_read, truth = read_ground_truth(out)
    assert layout_read.to_json() == meta["ground"]
    np.testing.assert_array_equal(truth.rgb, rgb)
    assert (truth.i0, truth.j0) == tuple(meta["cell_index_origin"])
    h, w = meta["shape"]
    assert rgb.shape == (h, w, 3) and rgb.dtype == np.uint8 and road.shape == (h, w)
    res, (i0, j0) = meta["resolution_m"], meta["cell_index_origin"]
    assert res == 0.1 and meta["origin_xy_m"] == pytest.approx([i0 * res, j0 * res])
    layout = GroundLayout.from_json(meta["ground"])
    ds = open_dataset(out)
    assert ds.ground_truth is not None
    path = ds.ground_truth.xy
    rows, cols = np.nonzero(rgb.any(axis=2))
    pick = np.random.default_rng(2).choice(len(rows), 3000, replace=False)
    rows, cols = rows[pick], cols[pick]
    centres = np.column_stack([(i0 + cols + 0.5) * res, (j0 + h - 1 - rows + 0.5) * res])
    expected = np.clip(np.rint(ground_colour(centres, layout, footprint_m=res)), 0, 255)
    np.testing.assert_array_equal(rgb[rows, cols], expected)
    np.testing.assert_array_equal(road[rows, cols], ground_kind(centres, layout) == ROAD)
    near = np.min(np.linalg.norm(centres[:, None, :] - path[None, ::10], axis=2), axis=1)
    assert near.max() < meta["band_m"] + 0.5
    # Every cell within 20 m of the path is in the raster (what coverage is counted on).
    rng = np.random.default_rng(3)
    angle, radius = rng.uniform(0, 2 * np.pi, 3000), 20.0 * np.sqrt(rng.random(3000))
    around = path[rng.integers(0, len(path), 3000)]
    around = around + radius[:, None] * np.column_stack([np.cos(angle), np.sin(angle)])
    col = np.floor(around[:, 0] / res).astype(int) - i0
    row = h - 1 - (np.floor(around[:, 1] / res).astype(int) - j0)
    assert rgb[row, col].any(axis=1).all()
    assert road.any()


def test_images_are_reproducible_and_leave_the_sensor_files_alone(
    tmp_path: Path, stereo_drive: tuple[Path, dict]
) -> None:
    first, _ = stereo_drive
    again, plain = tmp_path / "again", tmp_path / "plain"
    generate_drive(again, SECONDS, seed=SEED, config=SynthConfig(stereo_images=True))
    generate_drive(plain, SECONDS, seed=SEED)
    images = sorted(str(p.relative_to(first)) for p in (first / "stereo_images").rglob("*.png"))
    for name in [*images, *TRUTH_FILES, "synth.json"]:
        assert (first / name).read_bytes() == (again / name).read_bytes(), name
    sensors = [f"sensor_data/{n}.csv" for n in ("lidar", "encoder", "fog")]
    for name in [*sensors, "ground_truth.tum", "param/left_camera.yaml"]:
        assert (first / name).read_bytes() == (plain / name).read_bytes(), name
    assert not (plain / "stereo_images").exists()
    assert not any((plain / name).exists() for name in TRUTH_FILES)
    with_images = json.loads((first / "synth.json").read_text())
    without = json.loads((plain / "synth.json").read_text())
    assert without["counts"]["stereo_pairs"] == 0 and "stereo" not in without
    assert not STEREO_RENDER_FIELDS & without["config"].keys()
    assert with_images["config"].keys() >= STEREO_RENDER_FIELDS
    for key in ("route", "true", "world", "start_ns", "end_ns"):
        assert with_images[key] == without[key], key
    # The renderer's look is the one scene_look reports for the seed.
    look = scene_look(SEED, build_scene(SEED, SECONDS))
    assert with_images["stereo"]["truth_road_cells"] > 0
    truth = json.loads((first / "ground_truth_texture.json").read_text())
    assert truth["ground"] == look.ground.to_json()


def test_stereo_settings_validate() -> None:
    assert SynthConfig(stereo_images=True).stereo_images
    assert SynthConfig(stereo_images=True).noiseless().stereo_pixel_noise == 0.0
    from slam_core.errors import ParameterError

    for bad in ({"stereo_hz": 0.0}, {"stereo_pixel_noise": -1.0},
                {"stereo_truth_resolution_m": 0.0}, {"stereo_max_distance_m": 0.5},
                {"stereo_baseline_mm": 300.0}):  # fmt: skip
        with pytest.raises(ParameterError):
            SynthConfig(stereo_images=True, **bad)  # type: ignore[arg-type]


def test_render_traversal_agrees_with_the_lidar_ray_caster() -> None:
    """``stereo.trace`` (which also names the box hit) finds the same first surface as
    ``raycast.cast_ray`` on random boxes and rays, from inside and outside the grid."""
    from slam_core.synth.raycast import _hit_box, box_table, build_grid, cast_ray
    from slam_core.synth.stereo import cell_tops, trace

    rng = np.random.default_rng(5)
    n = 200
    boxes = box_table(
        rng.uniform(-60, 60, (n, 2)),
        rng.uniform(0.2, 6.0, (n, 2)),
        np.where(rng.random(n) < 0.5, 0.0, rng.uniform(-np.pi, np.pi, n)),
        np.column_stack([rng.uniform(0.0, 0.5, n), rng.uniform(1.0, 30.0, n)]),
    )
    grid = build_grid(boxes, cell_m=4.0)
    tops = cell_tops(grid)
    args = grid.kernel_args()
    for _ in range(3000):
        ox, oy = rng.uniform(-90, 90, 2)
        oz = rng.uniform(0.5, 3.0)
        dx, dy, dz = rng.normal(size=3)
        norm = np.sqrt(dx * dx + dy * dy + dz * dz)
        dx, dy, dz = dx / norm, dy / norm, dz / norm
        expected = cast_ray(ox, oy, oz, dx, dy, dz, 100.0, args)
        fx, fy = (ox - grid.origin_x) / grid.cell_m, (oy - grid.origin_y) / grid.cell_m
        inside = 0 <= fx < grid.nx and 0 <= fy < grid.ny
        sx, sy = (int(fx), int(fy)) if inside else (-1, -1)
        t, k = trace(ox, oy, oz, dx, dy, dz, 100.0, args, tops, sx, sy)
        assert t == pytest.approx(expected, rel=1e-9, abs=1e-9)
        if k >= 0:
            assert _hit_box(boxes, k, ox, oy, oz, dx, dy, dz) == pytest.approx(t, rel=1e-9)
        elif t > 0:
            assert oz + t * dz == pytest.approx(0.0, abs=1e-9)  # the ground
