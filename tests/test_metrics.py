from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from slam_core.errors import DatasetError, GeometryError
from slam_core.io import tum
from slam_core.io.tum import read_tum, write_tum
from slam_core.metrics import align_se2, relative_pose_error, trajectory_error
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


def _tum_text(rng: np.random.Generator, n: int) -> str:
    """TUM lines with stamps of 0-9 decimals and fixed-point values of every magnitude
    and 0-17 decimals."""
    whole = np.sort(rng.integers(0, 9_000_000_000, n)) + np.arange(n)
    lines = []
    for w in whole:
        digits = int(rng.integers(0, 10))
        stamp = f"{w}.{int(rng.integers(0, 10**digits)):0{digits}d}" if digits else f"{w}"
        values = rng.normal(0, 10.0 ** rng.integers(-6, 9), 7)
        cells = [f"{v:.{int(rng.integers(0, 18))}f}" for v in values]
        lines.append(" ".join([stamp, *cells]))
    return "\n".join(lines) + "\n"


def test_tum_bulk_reader_equals_the_line_reader(tmp_path: Path) -> None:
    """The bulk path (pyarrow) gives the line reader's exact stamps and floats; any other
    form (comments, commas, double spaces, exponents, signed stamps, 10 decimals, int64
    overflow, nan) is left to the line reader."""
    rng = np.random.default_rng(7)
    path = tmp_path / "t.tum"
    for _ in range(5):
        path.write_text(_tum_text(rng, 500))
        bulk = tum._read_plain(path)
        assert bulk is not None
        lines = tum._read_lines(path)
        assert np.array_equal(bulk[0], lines[0]) and np.array_equal(bulk[1], lines[1])
    pose = "0 0 0 0 0 0 1"
    for text in ["# t x y z qx qy qz qw\n1.5 " + pose, "1.5,0,0,0,0,0,0,1", "1.5  " + pose,
                 "1e3 " + pose, "-1.5 " + pose, "1.1234567891 " + pose, "9999999999 " + pose,
                 "1.5 " + pose + " ", "1.5 0 0 0 0 0 0", "", "1.5 1e-5 0 0 0 0 0 1",
                 "1.5 nan 0 0 0 0 0 1", "+1.5 " + pose]:  # fmt: skip
        path.write_text(text + "\n")
        assert tum._read_plain(path) is None, text
    path.write_text("# header\n\n1.5 " + pose + "\n2 " + pose + "\n")
    assert read_tum(path).t_ns.tolist() == [1_500_000_000, 2_000_000_000]
    path.write_text("2 " + pose + "\n1 " + pose + "\n")
    with pytest.raises(DatasetError, match="1000000000 ns does not increase"):
        read_tum(path)


# --- relative pose error ------------------------------------------------------------


def _line(n: int, step: float, yaw_step: float = 0.0) -> Trajectory:
    """n poses along x, ``step`` metres and ``yaw_step`` rad apart, 1 s apart."""
    k = np.arange(n, dtype=np.float64)
    t = 1_000_000_000_000 + np.arange(n, dtype=np.int64) * 1_000_000_000
    return Trajectory(t, np.column_stack([step * k, np.zeros(n), yaw_step * k]))


def test_relative_pose_error_of_a_hand_computed_case() -> None:
    # Reference: 200 m straight at 1 m per pose; pairs (0, 100) and (100, 200).
    # Estimate: 1.01 m per pose with the heading turning 0.0005 rad per pose (positions
    # left on the line, so each pair's error is worked out below by hand).
    ref, est = _line(201, 1.0), _line(201, 1.01, 0.0005)
    rpe = relative_pose_error(est, ref, delta_m=100.0)
    assert rpe["pairs"] == 2
    # Pair 1 (yaw 0 at i): the estimate moves (101, 0) and turns 0.05 rad; the reference
    # (100, 0) and 0: translation error 1 m. Pair 2 (yaw 0.05 at i): the estimate moves
    # 101 (cos 0.05, -sin 0.05) = (100.8738, -5.0479): error sqrt(0.8738^2 + 5.0479^2).
    e2 = np.hypot(101 * np.cos(0.05) - 100, 101 * np.sin(0.05))
    assert e2 == pytest.approx(5.1230, abs=1e-4)
    assert rpe["translation_pct"] == pytest.approx((1.0 + e2) / 2)  # per 100 m of path
    assert rpe["translation_rmse_m"] == pytest.approx(np.sqrt((1.0 + e2**2) / 2))
    assert rpe["rotation_deg_per_100m"] == pytest.approx(np.degrees(0.05))
    assert rpe["rotation_rmse_deg"] == pytest.approx(np.degrees(0.05))


def test_relative_pose_error_ignores_a_rigid_motion_and_sees_a_scale_error() -> None:
    ref = _random_traj(2000, seed=9)
    a = 0.8
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    moved = Trajectory(ref.t_ns, np.column_stack([ref.xy @ rot.T + [40.0, -7.0], ref.yaw + a]))
    rpe = relative_pose_error(moved, ref, delta_m=50.0)
    assert rpe["pairs"] > 5
    assert rpe["translation_pct"] == pytest.approx(0.0, abs=1e-9)
    assert rpe["rotation_deg_per_100m"] == pytest.approx(0.0, abs=1e-9)
    line = _line(500, 1.0)
    scaled = Trajectory(line.t_ns, np.column_stack([1.02 * line.xy, line.yaw]))
    assert relative_pose_error(scaled, line, 50.0)["translation_pct"] == pytest.approx(2.0)


def test_relative_pose_error_refuses_a_path_shorter_than_delta() -> None:
    with pytest.raises(GeometryError, match="less than one delta of 100 m"):
        relative_pose_error(_line(50, 1.0), _line(50, 1.0), 100.0)


def test_relative_pose_error_equals_evo_rpe_in_metres() -> None:
    evo_metrics = pytest.importorskip("evo.core.metrics")
    from evo.core.trajectory import PoseTrajectory3D

    rng = np.random.default_rng(3)
    n = 3000
    yaw = np.cumsum(rng.normal(0.0, 0.03, n))
    xy = np.cumsum(np.column_stack([np.cos(yaw), np.sin(yaw)]) * rng.uniform(0.5, 1.5, (n, 1)), 0)
    t = 1_000_000_000_000 + np.arange(n, dtype=np.int64) * 100_000_000
    ref = Trajectory(t, np.column_stack([xy, yaw]))
    est = Trajectory(t, ref.poses + np.cumsum(rng.normal(0.0, [0.05, 0.05, 0.002], (n, 3)), 0))

    def to_evo(traj: Trajectory) -> PoseTrajectory3D:
        q = np.column_stack([np.cos(traj.yaw / 2), np.zeros((n, 2)), np.sin(traj.yaw / 2)])
        xyz = np.column_stack([traj.xy, np.zeros(n)])
        return PoseTrajectory3D(xyz, q, (traj.t_ns - t[0]) / 1e9)

    ours = relative_pose_error(est, ref, delta_m=100.0)
    for relation, key in (
        (evo_metrics.PoseRelation.translation_part, "translation_rmse_m"),
        (evo_metrics.PoseRelation.rotation_angle_deg, "rotation_rmse_deg"),
    ):
        rpe = evo_metrics.RPE(
            relation, delta=100.0, delta_unit=evo_metrics.Unit.meters, pairs_from_reference=True
        )
        rpe.process_data((to_evo(ref), to_evo(est)))
        assert len(rpe.error) == ours["pairs"]
        assert rpe.get_statistic(evo_metrics.StatisticsType.rmse) == pytest.approx(ours[key])
