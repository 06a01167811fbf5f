"""Odometry derived from a reference trajectory, for logs that carry poses, not wheel data.

A pose-to-pose step (dx, dy, dyaw) of a reference trajectory is generally not a single arc
a wheeled robot can drive (GMapping's corrected poses hold sideways corrections). Each step
is therefore realised as rotate in place, drive straight, rotate in place, which reaches the
next pose exactly. Those (distance, yaw change) samples are what wheel encoders and a gyro
measure, so drift (scale error, heading bias, noise) is added to them, and they turn into
wheel ticks and gyro increments that dead-reckon back to the same path (see
:mod:`slam_core.motion`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam_core import fpmath
from slam_core.calibration import EncoderParams
from slam_core.motion import integrate
from slam_core.se2 import wrap
from slam_core.trajectory import Trajectory


@dataclass(frozen=True)
class WheelPath:
    """A drivable path sampled at fixed times.

    ``t_ns`` (K,) int64; ``poses`` (K, 3) world [x, y, yaw]; ``distance`` and ``d_yaw``
    (K-1,) the signed distance (m) and yaw change (rad) of each sample step.
    """

    t_ns: np.ndarray
    poses: np.ndarray
    distance: np.ndarray
    d_yaw: np.ndarray

    @property
    def trajectory(self) -> Trajectory:
        return Trajectory(self.t_ns, self.poses)


def drivable_path(reference: Trajectory, rate_hz: float) -> WheelPath:
    """Rotate-drive-rotate realisation of ``reference`` sampled at ``rate_hz``.

    Every reference pose is reached exactly, and its stamp is a sample. Steps are driven
    backwards when the next position lies behind, so a reversing robot does not spin twice.
    """
    step_ns = round(1e9 / rate_hz)
    t_ref = reference.t_ns
    # The reference stamps themselves are samples, so the path passes through each pose.
    t = np.union1d(np.arange(t_ref[0], t_ref[-1] + 1, step_ns, dtype=np.int64), t_ref)
    p = reference.poses
    d = np.diff(p, axis=0)
    heading = fpmath.arctan2(d[:, 1], d[:, 0])
    length = np.hypot(d[:, 0], d[:, 1])
    turn1 = np.where(length > 1e-9, wrap(heading - p[:-1, 2]), 0.0)
    backwards = np.abs(turn1) > np.pi / 2
    turn1 = np.where(backwards, wrap(turn1 - np.pi), turn1)
    signed = np.where(backwards, -length, length)
    turn2 = d[:, 2] - turn1
    # Each step's time is split in three equal phases; cumulative "progress" of the three
    # phases is piecewise linear in time, so any sample time maps to a pose in closed form.
    seg = np.clip(np.searchsorted(t_ref, t, side="right") - 1, 0, len(t_ref) - 2)
    frac = (t - t_ref[seg]) / (t_ref[seg + 1] - t_ref[seg])
    f1 = np.clip(frac * 3.0, 0.0, 1.0)
    f2 = np.clip(frac * 3.0 - 1.0, 0.0, 1.0)
    f3 = np.clip(frac * 3.0 - 2.0, 0.0, 1.0)
    yaw_mid = p[seg, 2] + turn1[seg]
    poses = np.empty((t.shape[0], 3))
    poses[:, 0] = p[seg, 0] + f2 * signed[seg] * np.cos(yaw_mid)
    poses[:, 1] = p[seg, 1] + f2 * signed[seg] * np.sin(yaw_mid)
    poses[:, 2] = p[seg, 2] + f1 * turn1[seg] + f3 * turn2[seg]
    # Phase progress differences per sample step give distance and yaw change; a sample
    # step that crosses a reference stamp sums the parts of both segments.
    progress_d = np.concatenate([[0.0], np.cumsum(signed)])
    progress_y = np.concatenate([[0.0], np.cumsum(d[:, 2])])
    cum_d = progress_d[seg] + f2 * signed[seg]
    cum_y = progress_y[seg] + f1 * turn1[seg] + f3 * turn2[seg]
    return WheelPath(t, poses, np.diff(cum_d), np.diff(cum_y))


@dataclass(frozen=True)
class DriftModel:
    """Errors of a wheel odometer and gyro, applied to a drivable path.

    ``scale_error``: relative error on distance (a wheel diameter off by this fraction);
    ``yaw_bias``: gyro bias in rad/s; ``distance_noise``: relative white noise per sample;
    ``yaw_noise``: heading random walk in rad per sqrt(s).
    """

    scale_error: float = 0.02
    yaw_bias: float = 0.002
    distance_noise: float = 0.02
    yaw_noise: float = 0.002


def drifted(path: WheelPath, model: DriftModel, rng: np.random.Generator) -> WheelPath:
    """The path as a drifting odometer would report it, from the same first pose."""
    n = path.distance.shape[0]
    dt = np.diff(path.t_ns) / 1e9
    distance = path.distance * (1.0 + model.scale_error)
    distance = distance * (1.0 + model.distance_noise * rng.standard_normal(n))
    d_yaw = (
        path.d_yaw + model.yaw_bias * dt + model.yaw_noise * np.sqrt(dt) * rng.standard_normal(n)
    )
    return WheelPath(path.t_ns, integrate(path.poses[0], distance, d_yaw), distance, d_yaw)


def wheel_ticks(path: WheelPath, encoder: EncoderParams) -> np.ndarray:
    """(K, 2) cumulative int64 [left, right] ticks that dead-reckon to ``path``.

    Rounding the cumulative distance keeps quantisation error bounded instead of summing it.
    """
    half_base = encoder.wheel_base / 2.0
    wheels = np.column_stack(
        [path.distance - path.d_yaw * half_base, path.distance + path.d_yaw * half_base]
    )
    cumulative = np.vstack([np.zeros((1, 2)), np.cumsum(wheels, axis=0)])
    return np.round(cumulative / np.array(encoder.metres_per_tick)).astype(np.int64)


def gyro_increments(path: WheelPath, per_step: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """(F,) stamps and (F, 3) [d_roll, d_pitch, d_yaw] increments, ``per_step`` per path step.

    Sample j holds the yaw change over (t_{j-1}, t_j], so the samples inside one path step
    sum to that step's yaw change exactly.
    """
    t0, t1 = path.t_ns[:-1], path.t_ns[1:]
    k = np.arange(1, per_step + 1)
    t = (t0[:, None] + (t1 - t0)[:, None] * k[None, :] // per_step).ravel()
    delta = np.zeros((t.shape[0], 3))
    delta[:, 2] = np.repeat(path.d_yaw / per_step, per_step)
    return t, delta
