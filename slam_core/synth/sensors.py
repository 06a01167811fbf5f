"""Sensor models of the generator: clocks, wheel encoders, fibre-optic gyro, lidar noise.

Each takes the true drive and an explicit ``rng``; nothing here touches files.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TrueSensorParams:
    """Calibration the files do not state: the truth the noisy logs were made from.

    Diameters in metres, gyro bias in rad/s about the gyro's z axis, tick phase in [0, 1).
    """

    left_diameter_m: float
    right_diameter_m: float
    gyro_bias_rad_s: float
    initial_counts: tuple[int, int]
    tick_phase: tuple[float, float]


def signed_uniform(rng: np.random.Generator, low: float, high: float) -> float:
    """A magnitude uniform in [low, high] with a random sign."""
    return float(rng.choice([-1.0, 1.0]) * rng.uniform(low, high))


def clock(
    rng: np.random.Generator, start_ns: int, rate_hz: float, duration_s: float, jitter: float
) -> np.ndarray:
    """(N,) int64 stamps every 1/rate_hz from ``start_ns`` over ``duration_s``.

    Each stamp is offset by uniform +-``jitter`` periods (< 0.5, so they stay increasing).
    """
    period_ns = 1e9 / rate_hz
    n = int(np.floor(duration_s * rate_hz)) + 1
    offsets = np.arange(n) * period_ns + rng.uniform(-jitter, jitter, n) * period_ns
    offsets[0] = max(offsets[0], 0.0)
    return start_ns + np.rint(offsets).astype(np.int64)


def encoder_counts(
    rng: np.random.Generator,
    wheel_travel_m: np.ndarray,
    truth: TrueSensorParams,
    resolution: int,
    slip_sigma: float,
) -> np.ndarray:
    """(E, 2) int64 cumulative [left, right] ticks from (E, 2) true wheel travel in metres.

    Each interval's travel gets relative Gaussian slip noise (zero when standing still),
    then the cumulative travel is quantised to whole ticks of the TRUE wheel size, so the
    rounding never accumulates.
    """
    steps = np.diff(wheel_travel_m, axis=0)
    if slip_sigma > 0:
        steps = steps * (1.0 + rng.normal(0.0, slip_sigma, steps.shape))
    travel = np.vstack([np.zeros((1, 2)), np.cumsum(steps, axis=0)])
    per_tick = np.pi * np.array([truth.left_diameter_m, truth.right_diameter_m]) / resolution
    ticks = np.floor(travel / per_tick + np.array(truth.tick_phase)).astype(np.int64)
    return ticks + np.array(truth.initial_counts, dtype=np.int64)


def fog_increments(
    rng: np.random.Generator,
    fog_t: np.ndarray,
    yaw: np.ndarray,
    fog_rotation: np.ndarray,
    bias_rad_s: float,
    yaw_noise_rad: float,
    tilt_noise_rad: float,
) -> np.ndarray:
    """(F, 3) gyro angle increments [d_roll, d_pitch, d_yaw] in rad per sample, gyro frame.

    ``fog_t`` (F,) int64 stamps; ``yaw`` (F,) true vehicle yaw (rad, unwrapped) at them.
    Sample k holds the rotation over (t_{k-1}, t_k] (the first one over one period before
    the start, when the car drives straight), mapped into the gyro frame by
    ``fog_rotation`` (3, 3) (Vehicle2FOG R), plus bias * dt and white noise.
    """
    d_yaw = np.diff(yaw, prepend=yaw[0])
    vehicle = np.zeros((len(yaw), 3))
    vehicle[:, 2] = d_yaw
    gyro = vehicle @ np.asarray(fog_rotation)  # rows of R^T omega
    dt = np.diff(fog_t, prepend=fog_t[0] - int(np.median(np.diff(fog_t)))) / 1e9
    gyro[:, 2] += bias_rad_s * dt
    if yaw_noise_rad > 0:
        gyro[:, 2] += rng.normal(0.0, yaw_noise_rad, len(yaw))
    if tilt_noise_rad > 0:
        gyro[:, :2] += rng.normal(0.0, tilt_noise_rad, (len(yaw), 2))
    return gyro


def noisy_ranges(
    rng: np.random.Generator,
    ranges: np.ndarray,
    max_range: float,
    sigma_m: float,
    dropout_prob: float,
) -> np.ndarray:
    """(S, B) measured ranges from (S, B) true ranges (m, 0.0 = no return).

    Gaussian range noise on returns, random dropouts to 0.0, and anything pushed beyond
    ``max_range`` reported as no return.
    """
    out = ranges.copy()
    hit = out > 0
    if sigma_m > 0:
        out[hit] += rng.normal(0.0, sigma_m, int(hit.sum()))
        out[hit] = np.maximum(out[hit], 1e-3)
    if dropout_prob > 0:
        out[rng.random(out.shape) < dropout_prob] = 0.0
    out[out > max_range] = 0.0
    return out
