"""Run profiles chosen from the data: a car drive or an indoor laser log.

``slam run LOG --out R`` with no options must do the right thing on both kinds of log, and
the two want different settings: a car's tilted 100 m lidar at 10-15 m/s wants 0.2 m cells,
updates spaced by distance and a narrow yaw search; a robot's level laser at walking speed
wants 5 cm cells, every scan, a wide yaw search, the likelihood field and loop closure
(bench/RESULTS.md has the measurements behind each). :func:`resolve` picks the profile from
facts of the log itself (speed, scan rate, beam geometry, ranges), applies its values to
every field the user did not set, and records the choice with its reasons, so the summary
can say what was run and why. Explicit options always win.

``RunParams``' own defaults are the car profile, so a run with ``profile='car'`` is a run
with the defaults.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np

from slam_core import fpmath
from slam_core.config import RunParams
from slam_core.io.dataset import Dataset
from slam_core.motion import gyro_noise_of, odometry_of
from slam_core.posegraph_bias import MIN_STILL_S
from slam_core.trajectory import Trajectory, per_second_motion


class LogInputs(Protocol):
    """What the facts are measured on (``engine.SlamInputs`` is one)."""

    @property
    def scan_t(self) -> np.ndarray: ...
    @property
    def ranges(self) -> np.ndarray: ...
    @property
    def odometry(self) -> Trajectory: ...
    @property
    def gyro_noise(self) -> float | None: ...
    def beam_directions(self) -> np.ndarray: ...


# What differs from RunParams' defaults (the car profile) for an indoor laser log: the
# settings bench/bench_carmen.py measured on the Intel and ACES logs.
INDOOR: dict[str, Any] = {
    "resolution": 0.05,
    "min_range": 0.1,
    "max_range": 40.0,
    "update_distance": 0.0,
    "update_yaw": 0.0,
    "yaw_offsets": 10,
    "yaw_step_deg": 0.3,
    "yaw_sigma_deg": 2.0,
    "offset_sigma": 0.15,
    "correlation": "field",
    "field_sigma": 0.2,
    "loop_closure": True,
}
PROFILES: dict[str, dict[str, Any]] = {"car": {}, "indoor": INDOOR}
# A car whose gyro holds its heading (a fibre-optic gyro: the matrix's drives drift 5-20
# deg/h, a MEMS gyro hundreds): incidence-aware misses, motion noise with the same spread
# per metre at any scan rate, and the gyro heading prior. On the accuracy matrix (24 cells,
# bench/RESULTS.md, session 4) better than the defaults on 22 cells, worse on 2 (city
# 100 Hz s2 0.30 -> 0.36 m, mixed 20 Hz s2 1.24 -> 1.66 m), mean aligned ATE 3.98 -> 0.86
# m, worst 13.4 -> 2.05 m, cells worse than dead reckoning 15 -> 1. Without the heading
# prior they lose on suburb and mixed, and the prior itself fails a gyro of 400-800 deg/h
# (tests/test_engine.py), hence only for a gyro measured to be good. With such a gyro the
# back end chains the odometry calibrated by the lidar (distance scale) and the filter
# (gyro bias), and loop closure is better than the filter alone on all 24 cells (session
# 6: mean 0.92 -> 0.08 m, worst 2.27 -> 0.45 m, worst raw 3.50 -> 0.83 m, 21 cells within
# 0.1 of dead reckoning; the 1160 s drive 0.41 -> 0.04 m).
CAR_GOOD_GYRO: dict[str, Any] = {
    "free_stop": 0.4,
    "noise_xy_frac": 0.0,
    "noise_xy_per_sqrt_m": 0.0212,
    "heading_sigma_deg": 0.2,
    "loop_closure": True,
}
# Heading drift while standing still (deg/h) up to which the gyro counts as good: a
# fibre-optic gyro drifts 0.1-10 deg/h, a MEMS one hundreds; the matrix covers 5-20.
GOOD_GYRO_MAX_DRIFT_DEG_H = 30.0
# Without stops to measure the drift, the gyro's white noise (angle random walk, deg/sqrt(h))
# up to which it counts as good: fibre-optic gyros 0.01-0.1 (KVH DSP-1760 0.012, DSP-3000
# 0.067), the project's generator 0.22, MEMS rate gyros 0.3 and more.
GOOD_GYRO_MAX_NOISE_DEG_SQRT_H = 0.25
DEG_SQRT_H = math.radians(1.0) / 60.0  # rad/sqrt(s) per deg/sqrt(h)

# A vehicle whose 90th-percentile moving speed is below this is a walking-speed robot.
INDOOR_MAX_SPEED_MPS = 3.0
# Beams within this angle of the horizontal plane count as a level (2D) scanner.
LEVEL_MAX_ELEVATION_DEG = 3.0


@dataclass(frozen=True)
class LogFacts:
    """What the profile is chosen from, all measured on the log's own data."""

    scan_rate_hz: float
    beams: int
    max_beam_elevation_deg: float
    range_p99_m: float
    speed_p90_mps: float
    travel_per_scan_m: float
    # median heading change over the whole seconds the vehicle stood still (deg/h; the
    # gyro's drift, as the odometry integrates it), None with too few still seconds
    still_heading_drift_deg_h: float | None = None
    # the gyro's angle random walk from its own samples, moving or not (deg/sqrt(h))
    gyro_noise_deg_sqrt_h: float | None = None


@dataclass(frozen=True)
class ProfileChoice:
    name: str
    reasons: tuple[str, ...]
    facts: LogFacts
    # fields the profile set (not given by the user), with their values
    applied: dict[str, Any]

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "reasons": list(self.reasons),
            "facts": {
                k: round(v, 4) if isinstance(v, float) else v for k, v in asdict(self.facts).items()
            },
            "applied": dict(self.applied),
        }


def log_facts(inputs: LogInputs) -> LogFacts:
    """Scan rate, beam geometry, range and speed of the engine's inputs.

    Speed comes from the odometry (encoders + gyro, or the log's odometry), over the
    samples where the vehicle moves, so a long stop does not make a car look slow.
    """
    t = inputs.scan_t
    dt = np.diff(t).astype(np.float64) * 1e-9
    rate = float(1.0 / np.median(dt)) if dt.size else 0.0
    z = inputs.beam_directions()[:, 2]
    elevation = (
        float(np.rad2deg(fpmath.arcsin(np.clip(np.abs(z), 0.0, 1.0))).max()) if z.size else 0.0
    )
    rows = inputs.ranges[:: max(1, inputs.ranges.shape[0] // 2000)]
    valid = rows[rows > 0]
    range_p99 = float(np.percentile(valid, 99)) if valid.size else 0.0
    odo = inputs.odometry
    # over whole seconds: a per-sample speed over a microsecond step is meaningless
    speed, turn = per_second_motion(odo.t_ns, odo.poses)
    turn = np.abs(turn[speed < 1e-3])
    drift = float(np.rad2deg(np.median(turn)) * 3600.0) if turn.size >= MIN_STILL_S else None
    moving = speed[speed > 0.05]
    speed_p90 = float(np.percentile(moving, 90)) if moving.size else 0.0
    at_scans = odo.interpolate(t)[:, :2] if t.shape[0] > 1 else np.zeros((0, 2))
    travel = float(np.hypot(*np.diff(at_scans, axis=0).T).sum()) / max(1, t.shape[0] - 1)
    return LogFacts(
        scan_rate_hz=rate,
        beams=int(inputs.ranges.shape[1]),
        max_beam_elevation_deg=elevation,
        range_p99_m=range_p99,
        speed_p90_mps=speed_p90,
        travel_per_scan_m=travel,
        still_heading_drift_deg_h=drift,
        gyro_noise_deg_sqrt_h=None if inputs.gyro_noise is None else inputs.gyro_noise / DEG_SQRT_H,
    )


def choose_profile(facts: LogFacts) -> tuple[str, tuple[str, ...]]:
    """'indoor' for a walking-speed vehicle, else 'car'; with the reasons, in words."""
    level = facts.max_beam_elevation_deg <= LEVEL_MAX_ELEVATION_DEG
    geometry = (
        f"beams within {facts.max_beam_elevation_deg:.1f} deg of level"
        if level
        else f"beams tilted up to {facts.max_beam_elevation_deg:.1f} deg"
    )
    speed = f"90th-percentile speed {facts.speed_p90_mps:.2f} m/s"
    rate = f"{facts.scan_rate_hz:.1f} Hz scans, {facts.travel_per_scan_m:.3f} m per scan"
    if facts.speed_p90_mps < INDOOR_MAX_SPEED_MPS:
        why = f"{speed} < {INDOOR_MAX_SPEED_MPS} m/s (walking speed)"
        return "indoor", (why, geometry, rate)
    return "car", (f"{speed} >= {INDOOR_MAX_SPEED_MPS} m/s (road speed)", geometry, rate)


def good_gyro(facts: dict[str, Any] | LogFacts | None) -> bool:
    """The log's gyro held its heading while the vehicle stood still; for a log that never
    stands still, its white noise is that of a fibre-optic gyro (measured, so False when
    the facts do not say)."""
    if facts is None:
        return False
    got = asdict(facts) if isinstance(facts, LogFacts) else facts
    drift = got.get("still_heading_drift_deg_h")
    if drift is not None:
        return float(drift) <= GOOD_GYRO_MAX_DRIFT_DEG_H
    noise = got.get("gyro_noise_deg_sqrt_h")
    return noise is not None and float(noise) <= GOOD_GYRO_MAX_NOISE_DEG_SQRT_H


def profile_fields(name: str, facts: dict[str, Any] | LogFacts | None) -> dict[str, Any]:
    """The values profile ``name`` sets, for a log with these facts."""
    if name == "car" and good_gyro(facts):
        return dict(CAR_GOOD_GYRO)
    return dict(PROFILES[name])


def apply_profile(
    params: RunParams, name: str, facts: dict[str, Any] | LogFacts | None = None
) -> tuple[RunParams, dict[str, Any]]:
    """``params`` with profile ``name``'s values (for a log with ``facts``) on every field
    the user did not set.

    The result names the profile and has every field set, so resolving it again changes
    nothing (a resumed job re-derives the same parameters).
    """
    given = params.model_fields_set
    applied = {k: v for k, v in profile_fields(name, facts).items() if k not in given}
    values = {**params.model_dump(), **applied, "profile": name}
    return RunParams.model_validate(values), applied


def resolve(params: RunParams, inputs: LogInputs) -> tuple[RunParams, ProfileChoice]:
    """The effective parameters of a run over ``inputs`` and the profile choice.

    ``params.profile`` 'auto' chooses from the data; 'car' or 'indoor' forces one.
    """
    facts = log_facts(inputs)
    if params.profile == "auto":
        name, reasons = choose_profile(facts)
    else:
        name, reasons = params.profile, ("set by the user",)
    effective, applied = apply_profile(params, name, facts)
    if name == "car":
        drift, noise = facts.still_heading_drift_deg_h, facts.gyro_noise_deg_sqrt_h
        measured = "heading drift standing still " + (
            f"{drift:.1f} deg/h"
            if drift is not None
            else "not measured"
            + ("" if noise is None else f"; gyro noise {noise:.3f} deg/sqrt(h) while moving")
        )
        reasons = (
            *reasons,
            measured + (": a good gyro" if good_gyro(facts) else ": no gyro heading prior"),
        )
    return effective, ProfileChoice(name, reasons, facts, applied)


@dataclass(frozen=True)
class _DatasetView:
    """A dataset seen as :class:`LogInputs` without building the engine's inputs."""

    scan_t: np.ndarray
    ranges: np.ndarray
    odometry: Trajectory
    angles: np.ndarray
    rotation: np.ndarray
    gyro_noise: float | None

    def beam_directions(self) -> np.ndarray:
        d = np.stack([np.cos(self.angles), np.sin(self.angles), np.zeros_like(self.angles)], 1)
        return np.asarray(d @ self.rotation.T)


def dataset_profile(dataset: Dataset, odometry: Trajectory | None = None) -> ProfileChoice:
    """The profile 'auto' picks for ``dataset`` (what ``slam info`` and the service show)."""
    view = _DatasetView(
        dataset.lidar_t,
        dataset.lidar_ranges,
        odometry_of(dataset) if odometry is None else odometry,
        np.asarray(dataset.beam_angles(), dtype=np.float64),
        np.asarray(dataset.calibration.vehicle_to_lidar.rotation, dtype=np.float64),
        gyro_noise_of(dataset),
    )
    return resolve(RunParams(), view)[1]
