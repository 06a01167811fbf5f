from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from slam_core.calibration import Extrinsic
from slam_core.io.paramfiles import read_calibration
from slam_core.lidar import (
    height_band_mask,
    points_in_lidar,
    points_in_vehicle,
    sensor_origin_world,
    valid_mask,
    vehicle_to_world,
)


def test_valid_mask_drops_no_return_and_out_of_range() -> None:
    r = np.array([0.0, 1.9, 2.0, 50.0, 75.0, 75.1])
    assert valid_mask(r, 2.0, 75.0).tolist() == [False, False, True, True, True, False]


def test_points_in_lidar_polar_to_cartesian() -> None:
    angles = np.deg2rad([0.0, 90.0, 180.0])
    p = points_in_lidar(np.array([[2.0, 3.0, 4.0]]), angles)
    assert p.shape == (1, 3, 3)
    assert np.allclose(p[0], [[2, 0, 0], [0, 3, 0], [-4, 0, 0]], atol=1e-12)


def test_real_lidar_is_tilted_as_documented(real_param_dir: Path) -> None:
    cal = read_calibration(real_param_dir)
    angles = np.deg2rad([0.0, 90.0, 180.0])
    d = (
        points_in_vehicle(np.ones(3), angles, cal.vehicle_to_lidar)
        - cal.vehicle_to_lidar.translation
    )
    forward, left, right = d[1], d[0], d[2]
    assert forward[0] > 0.75 and np.rad2deg(np.arcsin(forward[2])) == pytest.approx(37.2, abs=0.5)
    assert left[1] > 0.99 and abs(left[2]) < 0.01  # beam 0 deg: left, level
    assert right[1] < -0.99 and abs(right[2]) < 0.01  # beam 180 deg: right, level


def test_vehicle_to_world_and_inverse_round_trip() -> None:
    rng = np.random.default_rng(3)
    pts = rng.normal(0, 10, (5, 30, 2))
    poses = rng.normal(0, 5, (5, 3))
    world = vehicle_to_world(pts, poses)
    c, s = np.cos(poses[:, 2])[:, None], np.sin(poses[:, 2])[:, None]
    dx, dy = world[..., 0] - poses[:, 0, None], world[..., 1] - poses[:, 1, None]
    back = np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)
    assert np.allclose(back, pts)
    # A rotation by pi/2 maps the vehicle x axis onto world y.
    assert np.allclose(
        vehicle_to_world(np.array([[1.0, 0]]), np.array([0, 0, np.pi / 2])), [[0, 1]]
    )


def test_height_band_and_sensor_origin() -> None:
    ext = Extrinsic(np.eye(3), np.array([1.0, 0.5, 2.0]))
    pts = points_in_vehicle(np.array([1.0, 2.0]), np.array([0.0, 0.0]), ext)
    assert height_band_mask(pts, 1.5, 2.5).all() and not height_band_mask(pts, 0, 1).any()
    origin = sensor_origin_world(ext, np.array([[10.0, 0.0, np.pi / 2]]))
    assert np.allclose(origin, [[9.5, 1.0]])
