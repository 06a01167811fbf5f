"""SE(2) arithmetic (slam_core.se2): round trips on seeded random poses, frames, wrapping."""

from __future__ import annotations

import numpy as np

from slam_core.se2 import between, compose, inverse, relative_motion, wrap


def _poses(seed: int, n: int = 500) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform([-50, -50, -4], [50, 50, 4], size=(n, 3))


def test_compose_inverts_relative_motion() -> None:
    a, b = _poses(0), _poses(1)
    assert np.allclose(compose(a, relative_motion(a, b)), b)
    # The increment is in a's frame: straight ahead of a pose facing +y is +x.
    ahead = relative_motion(np.array([0, 0, np.pi / 2]), np.array([0, 2.0, np.pi / 2]))
    assert np.allclose(ahead, [2.0, 0.0, 0.0])


def test_consecutive_steps_rebuild_a_path() -> None:
    rng = np.random.default_rng(2)
    poses = np.cumsum(rng.normal(0, 1, (50, 3)), axis=0)
    steps = relative_motion(poses[:-1], poses[1:])
    assert np.allclose(compose(poses[:-1], steps), poses[1:])
    # Yaw stays continuous (unwrapped), so integrated headings never jump by 2 pi.
    assert np.array_equal(steps[:, 2], np.diff(poses[:, 2]))


def test_between_compose_inverse_round_trip() -> None:
    a, b = _poses(3, 20), _poses(4, 20)
    back = compose(a, between(a, b))
    np.testing.assert_allclose(back[:, :2], b[:, :2], atol=1e-12)
    np.testing.assert_allclose(wrap(back[:, 2] - b[:, 2]), 0.0, atol=1e-12)
    again = compose(compose(a, b), inverse(b))
    np.testing.assert_allclose(again[:, :2], a[:, :2], atol=1e-12)
    assert np.all(np.abs(between(a, b)[:, 2]) <= np.pi)


def test_one_increment_broadcasts_over_particles() -> None:
    particles = _poses(5, 30)
    inc = np.array([1.0, -0.5, 0.1])
    assert np.array_equal(compose(particles, inc), compose(particles, np.tile(inc, (30, 1))))


def test_wrap_is_in_the_half_open_interval() -> None:
    angles = np.linspace(-20, 20, 4001)
    wrapped = wrap(angles)
    assert np.all((wrapped >= -np.pi) & (wrapped < np.pi))
    assert np.allclose(np.cos(wrapped), np.cos(angles)) and np.allclose(
        np.sin(wrapped), np.sin(angles)
    )
    assert wrap(np.pi) == -np.pi
