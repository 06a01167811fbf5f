from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from slam_core.calibration import EncoderParams, Extrinsic
from slam_core.io.dataset import open_dataset
from slam_core.motion import (
    dead_reckon,
    gyro_white_noise,
    gyro_yaw_increments,
    integrate,
    odometry_of,
    sinc,
    velocities,
)
from slam_core.trajectory import Trajectory

ENC = EncoderParams(resolution=4096, left_diameter=0.6, right_diameter=0.62, wheel_base=1.5)


def _ticks(distance: np.ndarray, diameter: float) -> np.ndarray:
    return np.round(distance / (np.pi * diameter) * 4096).astype(np.int64)


def test_sinc_is_unnormalised() -> None:
    a = np.array([0.0, 0.3, -1.2])
    assert np.allclose(sinc(a), [1.0, np.sin(0.3) / 0.3, np.sin(1.2) / 1.2])


def test_straight_line_uses_each_wheels_own_diameter() -> None:
    t = np.arange(101, dtype=np.int64) * 10_000_000 + 10**18
    dist = np.linspace(0, 50.0, 101)  # 5 m/s for 1 s ... 50 m
    counts = np.column_stack([_ticks(dist, 0.6), _ticks(dist, 0.62)])
    fog_t = t[0] + 500_000 + np.arange(1000, dtype=np.int64) * 1_000_000
    traj = dead_reckon(t, counts, fog_t, np.zeros((1000, 3)), ENC)
    assert traj.poses[-1] == pytest.approx([50.0, 0.0, 0.0], abs=1e-3)
    v, w = velocities(t, np.full(100, 0.5), np.zeros(100))
    assert np.allclose(v, 50.0) and np.allclose(w, 0.0)


def test_full_circle_closes_and_has_the_right_radius() -> None:
    radius, speed, steps = 20.0, 8.0, 2000
    total_time = 2 * np.pi * radius / speed
    tau = total_time / steps
    distance = np.full(steps, speed * tau)
    d_yaw = np.full(steps, speed / radius * tau)
    poses = integrate(np.zeros(3), distance, d_yaw)
    # The sinc model is exact on arcs: every pose lies on the circle centred at (0, R).
    assert np.allclose(np.hypot(poses[:, 0], poses[:, 1] - radius), radius, atol=1e-9)
    assert poses[-1, :2] == pytest.approx([0.0, 0.0], abs=1e-9)
    assert poses[-1, 2] == pytest.approx(2 * np.pi)


def test_gyro_increments_partition_the_samples() -> None:
    rng = np.random.default_rng(1)
    fog_t = np.cumsum(rng.integers(900_000, 1_100_000, 5000)).astype(np.int64)
    delta = rng.normal(0, 1e-3, (5000, 3))
    stamps = np.sort(rng.choice(fog_t, 40, replace=False))
    inc = gyro_yaw_increments(fog_t, delta, stamps)
    inside = (fog_t > stamps[0]) & (fog_t <= stamps[-1])
    assert inc.sum() == pytest.approx(delta[inside, 2].sum())
    k = 7
    manual = delta[(fog_t > stamps[k]) & (fog_t <= stamps[k + 1]), 2].sum()
    assert inc[k] == pytest.approx(manual)


def test_gyro_mounting_rotation_is_applied() -> None:
    fog_t = np.arange(10, dtype=np.int64) + 1
    delta = np.zeros((10, 3))
    delta[:, 0] = 0.01  # the gyro's x axis points up in this mounting
    up_x = Extrinsic(np.array([[0.0, 0, -1], [0, 1, 0], [1, 0, 0]]), np.zeros(3))
    assert gyro_yaw_increments(fog_t, delta, np.array([0, 10]), up_x)[0] == pytest.approx(0.1)


def test_dead_reckoning_of_a_dataset_follows_the_arc(small_dataset: Path) -> None:
    odo = odometry_of(open_dataset(small_dataset))
    w, v, t = 0.1, 5.0, 4.0
    expected = [v / w * np.sin(w * t), v / w * (1 - np.cos(w * t)), w * t]
    assert odo.poses[-1] == pytest.approx(expected, abs=5e-3)
    assert odo.t_ns.dtype == np.int64 and len(odo) == 401


def test_interpolation_at_other_stamps() -> None:
    traj = Trajectory(
        t_ns=np.array([0, 10, 20], dtype=np.int64) + 10**18,
        poses=np.array([[0, 0, 0], [1, 2, 3.0], [2, 4, 7.0]]),
    )
    got = traj.interpolate(np.array([5, 15, 25, -5], dtype=np.int64) + 10**18)
    assert np.allclose(got, [[0.5, 1, 1.5], [1.5, 3, 5], [2, 4, 7], [0, 0, 0]])


def test_gyro_white_noise_is_measured_while_driving() -> None:
    """The angle random walk from the increments alone: turns, a bias and jittered stamps
    (rate x jitter) do not enter it; too few samples give None."""
    rng = np.random.default_rng(3)
    dt, arw = 1e-3, math.radians(0.07) / 60.0  # 1 kHz, 0.07 deg/sqrt(h)
    n = 120_000
    t_true = np.arange(n) * dt
    t_ns = np.round((t_true + rng.normal(0.0, 5e-6, n)) * 1e9).astype(np.int64)
    # straight, then a turn at 0.3 rad/s every 20 s
    rate = np.where((t_true % 20.0) > 15.0, 0.3 * np.sin(np.pi * (t_true % 20.0 - 15.0) / 5.0), 0.0)
    yaw = np.cumsum(rate * dt)
    d_yaw = np.diff(np.r_[0.0, yaw]) + 1e-4 * dt + rng.normal(0.0, arw * math.sqrt(dt), n)
    delta = np.column_stack([np.zeros(n), np.zeros(n), d_yaw])
    got = gyro_white_noise(np.sort(t_ns), delta)
    assert got is not None and abs(got / arw - 1.0) < 0.1
    assert gyro_white_noise(t_ns[:5000], delta[:5000]) is None
