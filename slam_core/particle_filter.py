"""Particle filter over planar poses: prediction, weight update, N_eff, resampling.

Numpy over (N, 3) particle arrays [x, y, yaw] in the world frame (m, rad), the motion
step compiled (it runs once per scan). All randomness comes from the
``np.random.Generator`` passed in.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Literal

import numpy as np
from numba import njit

from slam_core import fpmath
from slam_core.errors import GeometryError, ParameterError
from slam_core.se2 import compose


def _check_particles(particles: np.ndarray) -> None:
    if particles.ndim != 2 or particles.shape[1] != 3:
        raise GeometryError(f"particles must be (N, 3) [x, y, yaw], got {particles.shape}")


def motion_noise_sigma(
    increment: np.ndarray,
    xy_frac: float,
    yaw_frac: float,
    yaw_per_m: float = 0.0,
    xy_floor: float = 0.0,
    yaw_floor: float = 0.0,
    xy_sqrt: float = 0.0,
) -> np.ndarray:
    """(3,) noise std [x, y, yaw] (m, m, rad) of one step, in proportion to the motion.

    increment: (3,) [dx, dy, dyaw] body-frame odometry step (m, rad). The paper's model is
    ``xy_frac = yaw_frac = 0.1`` (std one tenth of the motion), so a car standing still
    gets no noise and does not drift. ``xy_sqrt * sqrt(dist)`` adds a random walk whose
    spread per metre driven does not depend on how often the steps come (the ``xy_frac``
    term spreads sqrt(n) times less over a distance cut in n scans).
    """
    dist = float(np.hypot(increment[0], increment[1]))
    s_xy = xy_frac * dist + xy_sqrt * np.sqrt(dist) + xy_floor
    s_yaw = yaw_frac * abs(float(increment[2])) + yaw_per_m * dist + yaw_floor
    return np.array([s_xy, s_xy, s_yaw])


def predict(
    particles: np.ndarray, increment: np.ndarray, sigma: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """Sample the motion model: each particle moves by ``increment`` plus Gaussian noise.

    particles: (N, 3) world poses (m, rad); increment: (3,) body-frame step (m, rad);
    sigma: (3,) noise std of the step's [dx, dy, dyaw]. Returns new (N, 3) poses. Draws
    exactly ``3 N`` normals from ``rng`` (none when every sigma is 0), so runs replay.
    """
    _check_particles(particles)
    if np.any(sigma > 0):
        out = np.empty_like(particles, dtype=np.float64)
        _compose_noisy(
            np.asarray(particles, dtype=np.float64),
            np.asarray(increment, dtype=np.float64),
            rng.standard_normal(particles.shape),
            np.asarray(sigma, dtype=np.float64),
            out,
        )
        return out
    return compose(particles, increment)


@njit(cache=True, nogil=True)
def _compose_noisy(
    particles: np.ndarray,
    increment: np.ndarray,
    normals: np.ndarray,
    sigma: np.ndarray,
    out: np.ndarray,
) -> None:
    """out (N, 3) = ``se2.compose(particles, increment + normals * sigma)``, the same
    operations in the same order (so the same floats), in one compiled call instead of a
    dozen numpy ones per scan."""
    for n in range(particles.shape[0]):
        dx = increment[0] + normals[n, 0] * sigma[0]
        dy = increment[1] + normals[n, 1] * sigma[1]
        dyaw = increment[2] + normals[n, 2] * sigma[2]
        c = np.cos(particles[n, 2])
        s = np.sin(particles[n, 2])
        out[n, 0] = particles[n, 0] + c * dx - s * dy
        out[n, 1] = particles[n, 1] + s * dx + c * dy
        out[n, 2] = particles[n, 2] + dyaw


def log_softmax_update(log_weights: np.ndarray, scores: np.ndarray, temperature: float) -> None:
    """Posterior log-weights in place: ``log w + score / T``, normalised (log-sum-exp = 0).

    log_weights, scores: (N,); the softmax of the correlation is the observation likelihood.
    """
    if not temperature > 0:
        raise ParameterError(f"temperature must be > 0, got {temperature}")
    log_weights += scores / temperature
    log_weights -= log_weights.max()
    log_weights -= math.log(float(fpmath.exp(log_weights).sum()))


def softmax(x: np.ndarray) -> np.ndarray:
    """(N,) probabilities ``exp(x) / sum(exp(x))``, computed without overflow."""
    e = fpmath.exp(np.asarray(x, dtype=np.float64) - np.max(x))
    return e / e.sum()


def effective_sample_size(weights: np.ndarray) -> float:
    """N_eff = 1 / sum(w^2) of (N,) normalised weights; between 1 and N."""
    return float(1.0 / np.sum(np.square(weights)))


# The resampling methods, by name: each gives the (N,) increasing draws in [0, 1) that pick
# the particles from the weights' cumulative sum. ``RunParams.resampling`` offers exactly
# these (``ResamplingMethod``; tests/test_filter.py keeps the two in step): a new method is
# a function and its two entries here.
ResamplingMethod = Literal["stratified", "systematic"]


def _stratified_draws(n: int, rng: np.random.Generator) -> np.ndarray:
    """One uniform draw in each of the N strata [i/N, (i+1)/N)."""
    return (np.arange(n) + rng.random(n)) / n


def _systematic_draws(n: int, rng: np.random.Generator) -> np.ndarray:
    """One uniform draw shared by all N strata."""
    return (np.arange(n) + rng.random()) / n


RESAMPLING: dict[str, Callable[[int, np.random.Generator], np.ndarray]] = {
    "stratified": _stratified_draws,
    "systematic": _systematic_draws,
}


def resample_indices(
    weights: np.ndarray,
    method: ResamplingMethod,
    rng: np.random.Generator,
) -> np.ndarray:
    """(N,) int64 indices of the particles drawn in proportion to (N,) normalised weights.

    'stratified': one uniform draw in each of the N strata [i/N, (i+1)/N); 'systematic':
    one draw shared by all strata. Both keep every particle of weight >= 1/N at least
    once, and a particle of weight w between floor(N w) and ceil(N w) times
    (systematic: exactly one of the two).
    """
    n = weights.shape[0]
    draws = RESAMPLING.get(method)
    if draws is None:
        raise ParameterError(f"unknown resampling method {method!r}")
    u = draws(n, rng)
    cdf = np.cumsum(weights)
    cdf[-1] = 1.0  # guard the last stratum against rounding
    return np.searchsorted(cdf, u, side="right").astype(np.int64)
