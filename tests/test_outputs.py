"""The standard outputs of a run, each read back by an independent reader: map.pgm/yaml as
ROS map_server reads them, KITTI and TUM through evo, points.ply through plyfile, run.rrd
through Rerun's own reader, and the pictures checked for what a person needs to read them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from PIL import Image

from slam_core.config import RunParams
from slam_core.frames import frame_caption
from slam_core.io.dataset import open_dataset
from slam_core.lidar import points_in_vehicle, valid_mask, vehicle_to_world
from slam_core.mapdraw import COLOURS, INK, STRIP_BACKGROUND, nice_length, two_colours
from slam_core.pipeline import run_slam

PARAMS = {"particles": 20, "seed": 2, "max_scans": 1200, "frame_every": 600, "rerun": True}


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    from slam_core.synth import SynthConfig, generate_drive

    root = tmp_path_factory.mktemp("outputs")
    drive = root / "drive"
    generate_drive(drive, 14.0, seed=5, config=SynthConfig(stereo_images=True), progress=False)
    out = root / "run"
    summary = run_slam(drive, out, RunParams(**PARAMS), progress=False)
    return out, summary


def load_map_server(yaml_path: Path) -> tuple[np.ndarray, dict[str, Any]]:
    """The OccupancyGrid data (rows = grid y from the bottom; 100 occupied, 0 free, -1
    unknown) and the metadata, as nav2's map_server builds them (map_io.cpp, trinary)."""
    meta = yaml.safe_load(yaml_path.read_text())
    image = np.asarray(Image.open(yaml_path.parent / meta["image"]), dtype=np.float64)
    shade = image.mean(axis=2) if image.ndim == 3 else image
    occ = shade / 255.0 if meta.get("negate", 0) else (255.0 - shade) / 255.0
    data = np.full(shade.shape, -1, np.int8)
    data[occ > meta["occupied_thresh"]] = 100
    data[occ < meta["free_thresh"]] = 0
    # map_server writes image row y to grid row (height - y - 1): the bottom row is y = 0.
    return data[::-1], meta


def test_map_server_files_load_as_nav2_reads_them(run: tuple[Path, dict[str, Any]]) -> None:
    out, summary = run
    grid, meta = load_map_server(out / "map.yaml")
    assert meta["mode"] == "trinary" and meta["origin"][2] == 0.0
    log_odds = np.load(out / "occupancy.npy")
    info = yaml.safe_load((out / "occupancy.json").read_text())
    assert grid.shape == log_odds.shape
    assert meta["resolution"] == pytest.approx(info["resolution"])
    assert meta["origin"][:2] == pytest.approx(info["origin"])
    expected = np.where(log_odds > 0, 100, np.where(log_odds < 0, 0, -1))
    assert np.array_equal(grid, expected)
    assert (grid == 100).sum() > 500 and (grid == 0).sum() > 10 * (grid == 100).sum()
    # The last scan's returns, placed with the last pose, fall on walls of the grid read
    # through the yaml's origin (the lower-left pixel's corner): no flip, no offset.
    drive = out.parent / "drive"
    dataset = open_dataset(drive)
    n = summary["scans_processed"]
    pose = np.loadtxt(out / "trajectory.tum")[-1]
    yaw = 2 * np.arctan2(pose[6], pose[7])
    ranges = dataset.lidar_ranges[n - 1]
    keep = valid_mask(ranges, 2.0, 75.0)
    pts = points_in_vehicle(ranges[keep], dataset.beam_angles()[keep],
                            dataset.calibration.vehicle_to_lidar)  # fmt: skip
    world = vehicle_to_world(pts[:, :2], np.array([pose[1], pose[2], yaw]))
    res, (ox, oy) = meta["resolution"], meta["origin"][:2]
    rows, cols = ((world[:, 1] - oy) // res).astype(int), ((world[:, 0] - ox) // res).astype(int)
    near_wall = np.zeros(len(rows), bool)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            near_wall |= grid[rows + dr, cols + dc] == 100
    assert len(rows) > 100 and near_wall.mean() > 0.8


def test_kitti_and_tum_read_by_evo_agree(run: tuple[Path, dict[str, Any]]) -> None:
    from evo.core import lie_algebra
    from evo.tools import file_interface

    out, summary = run
    kitti = file_interface.read_kitti_poses_file(str(out / "trajectory.kitti"))
    tum = file_interface.read_tum_trajectory_file(str(out / "trajectory.tum"))
    assert kitti.num_poses == tum.num_poses == summary["scans_processed"]
    assert np.allclose(kitti.positions_xyz, tum.positions_xyz, atol=1e-5)
    for a, b in zip(kitti.poses_se3[::97], tum.poses_se3[::97], strict=True):
        assert lie_algebra.is_se3(a)
        assert np.allclose(a[:3, :3], b[:3, :3], atol=1e-6)
    csv = np.loadtxt(out / "trajectory.csv", delimiter=",", skiprows=1)
    yaw = np.arctan2(kitti.poses_se3[-1][1, 0], kitti.poses_se3[-1][0, 0])
    assert yaw == pytest.approx(csv[-1, 3], abs=1e-6)


def test_points_ply_read_by_plyfile(run: tuple[Path, dict[str, Any]]) -> None:
    from plyfile import PlyData

    out, _ = run
    vertex = PlyData.read(str(out / "points.ply"))["vertex"]
    xyz = np.column_stack([vertex["x"], vertex["y"], vertex["z"]])
    label = np.asarray(vertex["label"])
    log_odds = np.load(out / "occupancy.npy")
    info = yaml.safe_load((out / "occupancy.json").read_text())
    walls = xyz[label == 1]
    assert len(walls) == (log_odds > 0).sum()
    cells = np.floor((walls[:, :2] - info["origin"]) / info["resolution"]).astype(int)
    assert (log_odds[cells[:, 1], cells[:, 0]] > 0).all()
    # The road points carry the texture's colours, one per covered texture cell.
    texture = np.load(out / "texture.npy")
    tex_info = yaml.safe_load((out / "texture.json").read_text())
    road = label == 2
    assert road.sum() == tex_info["cells_covered"] > 1000
    rgb = np.column_stack([vertex["red"], vertex["green"], vertex["blue"]])[road]
    col = np.floor((xyz[road, 0] - tex_info["origin"][0]) / tex_info["resolution"]).astype(int)
    row = (
        texture.shape[0]
        - 1
        - np.floor((xyz[road, 1] - tex_info["origin"][1]) / tex_info["resolution"]).astype(int)
    )
    assert np.array_equal(rgb, texture[row, col])


def test_rerun_recording_read_by_rerun(run: tuple[Path, dict[str, Any]]) -> None:
    from rerun.chunk import RrdReader

    out, summary = run
    chunks = RrdReader(out / "run.rrd").stream().to_chunks()
    rows: dict[str, int] = {}
    for chunk in chunks:
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    assert rows["/world/scan"] == rows["/world/vehicle"] == min(600, summary["scans_processed"])
    assert rows["/world/map"] == rows["/world/slam_path"] == rows["/world/dead_reckoning"] == 1
    assert rows["/camera/left"] == len(open_dataset(out.parent / "drive").images) > 5


def _colour_mask(rgb: np.ndarray, key: str) -> np.ndarray:
    return np.all(rgb == np.array(COLOURS[key], np.uint8), axis=2)


def test_occupancy_png_is_readable(run: tuple[Path, dict[str, Any]]) -> None:
    """A legend strip below the map (every legend colour present), start and end markers,
    and walls at least 2 px thick everywhere."""
    out, _ = run
    rgb = np.asarray(Image.open(out / "occupancy.png").convert("RGB"))
    h = np.load(out / "occupancy.npy").shape[0]
    strip = rgb[h:]
    assert strip.shape[0] > 20
    for key in COLOURS:
        assert _colour_mask(strip, key).any(), key
    picture = rgb[:h]
    assert _colour_mask(picture, "start").sum() > 20 and _colour_mask(picture, "end").sum() > 20
    walls = _colour_mask(picture, "occupied")
    # Every wall pixel has a wall neighbour in both directions: no 1-pixel-thin run.
    horizontal = walls[:, 1:] & walls[:, :-1]
    vertical = walls[1:, :] & walls[:-1, :]
    thick_h = np.zeros_like(walls)
    thick_h[:, 1:] |= horizontal
    thick_h[:, :-1] |= horizontal
    thick_v = np.zeros_like(walls)
    thick_v[1:, :] |= vertical
    thick_v[:-1, :] |= vertical
    assert (walls & ~(thick_h & thick_v)).sum() == 0


def test_frames_carry_time_and_scan_counter(run: tuple[Path, dict[str, Any]]) -> None:
    out, summary = run
    frames = sorted((out / "frames").glob("frame_*.png"))
    assert [f.name for f in frames] == ["frame_000600.png", "frame_001200.png"]
    assert frame_caption(6.0, 600, 1200) == "t 6.0 s  scan 600 / 1200"
    strips = []
    for frame in frames:
        rgb = np.asarray(Image.open(frame).convert("RGB"))
        background = np.all(rgb == np.array(STRIP_BACKGROUND, np.uint8), axis=2)
        top = int(np.nonzero(background.mean(axis=1) > 0.5)[0][0])  # the strip's first row
        strip = rgb[top:]
        ink = np.all(strip == np.array(INK, np.uint8), axis=2)
        assert ink.sum() > 100  # the scale bar's black half and the caption text
        assert (np.all(strip == 255, axis=2)).sum() > 50  # the scale bar's white half
        strips.append(strip)
    # The caption (time, scan counter) differs between the two frames.
    assert strips[0].shape != strips[1].shape or not np.array_equal(*strips)


@pytest.mark.parametrize(
    ("limit", "expected"), [(0.7, 0.5), (1.0, 1.0), (3.0, 2.0), (99.0, 50.0), (7000, 5000)]
)
def test_scale_bar_length_is_a_round_number(limit: float, expected: float) -> None:
    assert nice_length(limit) == expected


def test_two_colours_paints_as_a_masked_assignment() -> None:
    """The map picture's and the frames' two colours (OpenCV's table lookup) are the
    pixels of the masked assignment they replaced, for any mask layout, empty too."""
    rng = np.random.default_rng(4)
    off, on = COLOURS["unknown"], COLOURS["free"]
    full = rng.random((37, 53)) < 0.4
    for mask in (full, full[::-1], full[:, ::3], full[:0], np.ones((1, 1), bool)):
        expected = np.empty((*mask.shape, 3), np.uint8)
        expected[:] = off
        expected[mask] = on
        got = two_colours(mask, off, on)
        assert got.dtype == np.uint8 and np.array_equal(got, expected)
