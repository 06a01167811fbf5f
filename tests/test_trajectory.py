"""Per-second motion of a trajectory (slam_core.trajectory.per_second_motion)."""

from __future__ import annotations

import numpy as np

from slam_core.trajectory import SECOND_NS, per_second_motion


def test_still_seconds_show_the_heading_drift_and_moving_ones_the_distance() -> None:
    # 10 s still turning 1e-5 rad/s (a gyro's drift), then 10 s at 2 m/s; 100 Hz, jittered.
    rng = np.random.default_rng(0)
    t_s = np.arange(0.0, 20.0, 0.01) + rng.uniform(0.0, 0.004, 2000)
    x = np.where(t_s < 10.0, 0.0, 2.0 * (t_s - 10.0))
    poses = np.column_stack([x, np.zeros_like(x), 1e-5 * t_s])
    t_ns = 1_600_000_000 * SECOND_NS + np.round(t_s * 1e9).astype(np.int64)
    distance, turn = per_second_motion(t_ns, poses)
    assert distance.shape == turn.shape == (19,)
    still = distance < 1e-6
    assert int(still.sum()) == 9  # the tenth second already moves
    np.testing.assert_allclose(turn[still], 1e-5, rtol=1e-6)
    np.testing.assert_allclose(distance[10:], 2.0, rtol=1e-9)


def test_yaw_wrapped_at_pi_is_unwrapped_and_short_logs_give_nothing() -> None:
    t_ns = np.arange(0, 5 * SECOND_NS, SECOND_NS // 10, dtype=np.int64)
    yaw = np.angle(np.exp(1j * (3.1 + 0.02 * np.arange(t_ns.shape[0]))))  # crosses +pi
    _, turn = per_second_motion(t_ns, np.column_stack([np.zeros((50, 2)), yaw]))
    np.testing.assert_allclose(turn, 0.2, rtol=1e-9)
    empty = per_second_motion(t_ns[:15], np.zeros((15, 3)))
    assert empty[0].size == 0 and empty[1].size == 0
