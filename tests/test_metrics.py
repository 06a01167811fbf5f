from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from slam_core.io.tum import read_tum, write_tum
from slam_core.metrics import align_se2, trajectory_error
from slam_core.trajectory import Trajectory


def _random_traj(n: int = 300, seed: int = 4) -> Trajectory:
    rng = np.random.default_rng(seed)
    poses = np.cumsum(rng.normal(0, 0.5, (n, 3)), axis=0)
    t = 1_544_582_648_123_456_789 + np.arange(n, dtype=np.int64) * 10_000_003
    return Trajectory(t, poses)


def test_align_se2_recovers_a_rigid_motion() -> None:
    rng = np.random.default_rng(5)
    src = rng.normal(0, 20, (100, 2))
    a = 0.7
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    dst = src @ rot.T + [3.0, -4.0]
    r, t = align_se2(src, dst)
    assert np.allclose(r, rot) and np.allclose(t, [3.0, -4.0])


def test_trajectory_error_raw_and_aligned() -> None:
    ref = _random_traj()
    a = 0.3
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    moved = np.column_stack([ref.xy @ rot.T + [5.0, 1.0], ref.yaw + a])
    err = trajectory_error(Trajectory(ref.t_ns, moved), ref)
    assert err["aligned"]["rmse"] == pytest.approx(0.0, abs=1e-9)  # type: ignore[index]
    assert err["raw"]["rmse"] > 1.0  # type: ignore[index]
    noisy = Trajectory(ref.t_ns, ref.poses + [0.1, 0.0, 0.0])
    assert trajectory_error(noisy, ref, align=False)["raw"]["rmse"] == pytest.approx(0.1)  # type: ignore[index]


def test_tum_round_trip_is_exact_in_time(tmp_path: Path) -> None:
    traj = _random_traj()
    write_tum(tmp_path / "t.tum", traj)
    back = read_tum(tmp_path / "t.tum")
    assert np.array_equal(back.t_ns, traj.t_ns)
    assert np.allclose(back.xy, traj.xy, atol=1e-6)
    assert np.allclose(back.yaw, traj.yaw - traj.yaw[0] + back.yaw[0], atol=1e-6)
    assert np.allclose(np.cos(back.yaw - traj.yaw), 1.0)
    first = (tmp_path / "t.tum").read_text().split()[0]
    assert first == "1544582648.123456789"
