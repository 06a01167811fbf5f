"""Differential-drive motion from wheel encoders and a fibre-optic gyro (PAPER.md, eq. 26-34).

Between two encoder stamps: each wheel's distance from its count difference and its own
diameter, the yaw increment from the gyro samples in that interval, and the discrete-time
model

    x' = x + v tau sinc(w tau / 2) cos(theta + w tau / 2)
    y' = y + v tau sinc(w tau / 2) sin(theta + w tau / 2)
    theta' = theta + w tau

with sinc(a) = sin(a) / a. Everything is vectorised over the whole drive.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from slam_core.calibration import Calibration, EncoderParams, Extrinsic
from slam_core.errors import GeometryError
from slam_core.trajectory import Trajectory


class MotionInput(Protocol):
    """What the motion model reads from a dataset (``io.dataset.Dataset`` is one), named
    here so the model does not depend on the reader above it."""

    @property
    def calibration(self) -> Calibration: ...
    @property
    def encoder_t(self) -> np.ndarray: ...
    @property
    def encoder_counts(self) -> np.ndarray: ...
    @property
    def fog_t(self) -> np.ndarray: ...
    @property
    def fog_delta(self) -> np.ndarray: ...
    @property
    def odometry(self) -> Trajectory | None: ...


def sinc(a: np.ndarray) -> np.ndarray:
    """Unnormalised sinc, sin(a) / a, with sinc(0) = 1."""
    return np.sinc(np.asarray(a) / np.pi)


def vehicle_yaw(fog_delta: np.ndarray, fog: Extrinsic | None = None) -> np.ndarray:
    """(F,) per-sample yaw increments in the vehicle frame from the gyro's (F, 3) ones: its
    mounting rotation maps them (identity on the real car)."""
    rotation = np.eye(3) if fog is None else fog.rotation
    return np.asarray(fog_delta @ rotation[2])


def gyro_yaw_increments(
    fog_t: np.ndarray, fog_delta: np.ndarray, stamps: np.ndarray, fog: Extrinsic | None = None
) -> np.ndarray:
    """(M-1,) vehicle yaw change in radians between consecutive ``stamps`` (M,) int64 ns.

    ``fog_delta`` (F, 3) holds per-sample angle increments in the gyro frame; a sample
    stamped t belongs to the interval (t_{k-1}, t_k] containing it. The gyro's mounting
    rotation maps its increments into the vehicle frame (identity on the real car).
    """
    if fog_delta.ndim != 2 or fog_delta.shape != (fog_t.shape[0], 3):
        raise GeometryError(f"fog_delta must be (F, 3), got {fog_delta.shape}")
    d_yaw = vehicle_yaw(fog_delta, fog)
    cumulative = np.concatenate([[0.0], np.cumsum(d_yaw)])
    index = np.searchsorted(fog_t, stamps, side="right")
    return np.diff(cumulative[index])


def wheel_distances(counts: np.ndarray, encoder: EncoderParams) -> np.ndarray:
    """(E-1, 2) distance in metres of the left and right wheel between encoder rows.

    ``counts`` (E, 2) cumulative ticks; each wheel uses its own diameter.
    """
    mpt = np.array(encoder.metres_per_tick)
    return np.diff(counts, axis=0).astype(np.float64) * mpt


def integrate(start: np.ndarray, distance: np.ndarray, d_yaw: np.ndarray) -> np.ndarray:
    """(K+1, 3) poses from a start pose (3,) and K steps of travelled distance and yaw change.

    Uses the sinc form of eq. 34 (exact for a constant-curvature arc); v tau = distance and
    w tau = d_yaw, so the step lengths need no dt.
    """
    yaw = start[2] + np.concatenate([[0.0], np.cumsum(d_yaw)])
    mid = yaw[:-1] + d_yaw / 2.0
    chord = distance * sinc(d_yaw / 2.0)
    poses = np.empty((distance.shape[0] + 1, 3))
    poses[:, 0] = start[0] + np.concatenate([[0.0], np.cumsum(chord * np.cos(mid))])
    poses[:, 1] = start[1] + np.concatenate([[0.0], np.cumsum(chord * np.sin(mid))])
    poses[:, 2] = yaw
    return poses


def velocities(
    encoder_t: np.ndarray, distance: np.ndarray, d_yaw: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Linear (m/s) and angular (rad/s) velocity per encoder interval: (E-1,) each."""
    tau = np.diff(encoder_t) / 1e9
    return distance / tau, d_yaw / tau


def dead_reckon(
    encoder_t: np.ndarray,
    encoder_counts: np.ndarray,
    fog_t: np.ndarray,
    fog_delta: np.ndarray,
    encoder: EncoderParams,
    fog: Extrinsic | None = None,
    start: np.ndarray | None = None,
) -> Trajectory:
    """A pose at every encoder stamp from encoder counts and gyro increments.

    ``encoder_counts`` (E, 2) cumulative [left, right] ticks; the first pose is ``start``
    (default the origin, yaw 0). The centre distance is the mean of the two wheels.
    """
    if encoder_counts.shape != (encoder_t.shape[0], 2):
        raise GeometryError(f"encoder_counts must be (E, 2), got {encoder_counts.shape}")
    wheels = wheel_distances(encoder_counts, encoder)
    distance = wheels.mean(axis=1)
    d_yaw = gyro_yaw_increments(fog_t, fog_delta, encoder_t, fog)
    origin = np.zeros(3) if start is None else np.asarray(start, dtype=np.float64)
    return Trajectory(t_ns=encoder_t.copy(), poses=integrate(origin, distance, d_yaw))


def odometry_of(dataset: MotionInput) -> Trajectory:
    """The dataset's odometry: its own (a log that stores poses), else dead reckoning
    from encoders and gyro with its calibration. The one motion input of the engine."""
    if dataset.odometry is not None:
        return dataset.odometry
    cal = dataset.calibration
    return dead_reckon(
        dataset.encoder_t,
        dataset.encoder_counts,
        dataset.fog_t,
        dataset.fog_delta,
        cal.encoder,
        cal.vehicle_to_fog,
    )


# A gyro sample counts for its noise where the vehicle turns slower than this (rad/s,
# averaged over ~0.1 s): there a jitter of the stamps moves the increments by rate x
# jitter, far below a fibre-optic gyro's noise.
STRAIGHT_RATE = 0.01
# Samples needed to measure the noise (about 10 s at 1 kHz, 100 s at 100 Hz).
NOISE_MIN_SAMPLES = 10_000


def gyro_white_noise(
    fog_t: np.ndarray, fog_delta: np.ndarray, fog: Extrinsic | None = None
) -> float | None:
    """The gyro's angle random walk (rad/sqrt(s)) from its own increments, moving or not.

    The second difference of consecutive yaw increments cancels the vehicle's turning (its
    rate hardly changes over three samples) and the bias, and leaves the white noise at 6
    times its variance; measured on the straight stretches, with a robust spread (median
    absolute value) so that bumps and dropped samples do not inflate it. A drive that never
    stands still still has this (the drift standing still needs stops). None with fewer
    than ``NOISE_MIN_SAMPLES`` such samples.
    """
    if fog_t.shape[0] < 3 or fog_delta.shape != (fog_t.shape[0], 3):
        return None
    step = float(np.median(np.diff(fog_t))) * 1e-9
    if step <= 0:
        return None
    d_yaw = vehicle_yaw(fog_delta, fog)
    window = max(1, int(round(0.1 / step)))
    rate = np.convolve(d_yaw, np.ones(window) / (window * step), mode="same")
    second = np.diff(d_yaw, 2)
    straight = np.abs(rate[1:-1]) < STRAIGHT_RATE
    if int(straight.sum()) < NOISE_MIN_SAMPLES:
        return None
    sigma = 1.4826 * float(np.median(np.abs(second[straight]))) / np.sqrt(6.0)
    return sigma / np.sqrt(step)


def gyro_noise_of(dataset: MotionInput) -> float | None:
    """The angle random walk of the gyro the dataset's odometry integrates (rad/sqrt(s));
    None for a log that stores its own odometry or has no gyro samples."""
    if dataset.odometry is not None:
        return None
    return gyro_white_noise(dataset.fog_t, dataset.fog_delta, dataset.calibration.vehicle_to_fog)
