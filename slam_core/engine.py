"""Resumable particle-filter SLAM engine.

The engine runs over the lidar scans of a dataset (every ``scan_stride``-th one) and keeps
its whole state in numpy arrays, so a worker can run a range of scans, save the state,
and another process can restore it and go on: the result is bit for bit the result of the
uninterrupted run.

Per scan ``i`` (odometry pose ``o_i``, the dead-reckoned trajectory at the scan stamp):

1. prediction: the body-frame increment ``u = o_{i-1}^{-1} o_i`` (an encoder jump, i.e. a
   step faster than ``max_speed`` / ``max_yaw_rate``, is replaced by the last good
   velocity) plus Gaussian noise in proportion to ``|u|`` moves every particle;
2. once the car has moved ``update_distance`` (or turned ``update_yaw``) since the last
   update, and if the scan has at least ``min_points`` valid returns: correlation of the
   scan with the map over ``(2k+1)^2`` xy offsets (then 3 x 3 around the best one at each
   of the ``2 yaw_offsets`` yaw offsets) around each particle, minus a Gaussian prior on
   the offset and (``heading_sigma_deg``) a gyro heading prior per particle: its heading
   after the yaw offset, minus the odometry heading and a reference correction (a leaky
   average of estimate minus odometry heading over ``heading_distance`` metres), is
   penalised ``err^2 / (2 sigma^2)``, so the map cannot bend the heading away from the
   gyro faster than the reference follows; optionally moving each particle to its best
   offset; weights ``w ~ w exp(c / T)``. With ``correlation='field'`` the points are
   scored on a likelihood field instead of counted (``slam_core.likelihood``): every xy
   offset at every yaw offset, bilinear, and the best offset refined below a cell.
   Standing still therefore neither sharpens the weights on one repeated view nor
   saturates the map; spacing updates (as GMapping does) also keeps the cell-quantised
   correlation from random-walking the pose at 100 Hz;
3. the pose estimate (best particle, or weighted mean) is recorded and the scan is traced
   into the map from it; resampling (stratified or systematic) when N_eff < threshold N.

Public API (used by the worker service): ``SlamEngine(inputs, params)``, ``n_scans``,
``scans_done``, ``done``, ``run(max_scans, progress)``, ``state_dict()``,
``load_state_dict(d)``, ``save_state(path)``, ``SlamEngine.restore(inputs, params, path)``,
``result()``.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from slam_core import kernels, likelihood
from slam_core.calibration import Extrinsic
from slam_core.config import RunParams
from slam_core.errors import GeometryError, ParameterError, SlamError
from slam_core.grid import TiledGrid
from slam_core.particle_filter import (
    effective_sample_size,
    log_softmax_update,
    motion_noise_sigma,
    predict,
    relative_motion,
    resample_indices,
)
from slam_core.trajectory import Trajectory

STATE_VERSION = 1
TIMING_KEYS = ("prediction", "correlation", "weighting", "resampling", "mapping")
COUNTER_KEYS = (
    "updates",
    "resamples",
    "map_updates",
    "empty_scans",
    "stationary_scans",
    "skipped_updates",
    "odometry_jumps",
    "dropped_cells",
)


@dataclass(frozen=True)
class SlamInputs:
    """What the engine consumes, already read from a dataset.

    scan_t: (S,) int64 UNIX ns stamps of the lidar scans, increasing.
    ranges: (S, B) float32 ranges in metres (0 = no return).
    beam_angles: (B,) float64 beam angles in the lidar frame (rad, from x towards y).
    lidar_extrinsic: pose of the lidar in the vehicle frame (``p_v = R p_l + T``).
    odometry: dead-reckoned vehicle trajectory (any source), interpolated at scan stamps.
    """

    scan_t: np.ndarray
    ranges: np.ndarray
    beam_angles: np.ndarray
    lidar_extrinsic: Extrinsic
    odometry: Trajectory
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.scan_t.ndim != 1 or self.ranges.ndim != 2:
            raise GeometryError(
                f"scan_t must be (S,) and ranges (S, B), got {self.scan_t.shape}, "
                f"{self.ranges.shape}"
            )
        if self.ranges.shape[0] != self.scan_t.shape[0]:
            raise GeometryError(
                f"{self.scan_t.shape[0]} scan stamps but {self.ranges.shape[0]} range rows"
            )
        if self.beam_angles.shape != (self.ranges.shape[1],):
            raise GeometryError(
                f"{self.ranges.shape[1]} beams per scan but {self.beam_angles.shape} angles"
            )
        if self.scan_t.shape[0] and np.any(np.diff(self.scan_t) <= 0):
            raise GeometryError("scan stamps must be strictly increasing")
        if len(self.odometry) == 0:
            raise GeometryError("odometry trajectory is empty")

    def beam_directions(self) -> np.ndarray:
        """(B, 3) unit beam directions in the vehicle frame: ``R @ (cos a, sin a, 0)``."""
        a = np.asarray(self.beam_angles, dtype=np.float64)
        d_l = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)
        return np.ascontiguousarray(d_l @ np.asarray(self.lidar_extrinsic.rotation).T)


def _offset_tables(params: RunParams) -> tuple[np.ndarray, np.ndarray]:
    """Yaw offsets (Y,) in rad, 0 first, and the (Y, 2k+1, 2k+1) prior penalty on offsets.

    The prior, ``|d|^2 / (2 sigma^2) + dyaw^2 / (2 sigma_yaw^2)`` for an offset ``d`` in
    metres and ``dyaw`` in rad, is in correlation units (points): it keeps a flat
    correlation (a long straight street, a scan with few points) at the predicted pose.
    """
    step = np.deg2rad(params.yaw_step_deg)
    yaws = [0.0]
    for j in range(1, params.yaw_offsets + 1):
        yaws += [j * step, -j * step]
    yaw = np.array(yaws)
    k = params.offsets_k
    cells = np.arange(-k, k + 1, dtype=np.float64) * params.resolution
    dy, dx = np.meshgrid(cells, cells, indexing="ij")
    prior = np.zeros((len(yaw), 2 * k + 1, 2 * k + 1))
    if params.offset_sigma is not None:
        prior += ((dx**2 + dy**2) / (2.0 * params.offset_sigma**2))[None]
    if params.yaw_sigma_deg is not None:
        prior += (yaw**2 / (2.0 * np.deg2rad(params.yaw_sigma_deg) ** 2))[:, None, None]
    return yaw, prior


class SlamEngine:
    """Particle-filter SLAM over ``inputs`` with ``params``; see the module docstring."""

    def __init__(self, inputs: SlamInputs, params: RunParams) -> None:
        self.inputs = inputs
        self.params = params
        idx = np.arange(0, inputs.scan_t.shape[0], params.scan_stride, dtype=np.int64)
        if params.max_scans is not None:
            idx = idx[: params.max_scans]
        self._scan_index = idx
        self._scan_t = inputs.scan_t[idx]
        self._odo = inputs.odometry.interpolate(self._scan_t)
        self._directions = inputs.beam_directions()
        self._translation = np.asarray(inputs.lidar_extrinsic.translation, dtype=np.float64)
        self._sensor_xy = np.ascontiguousarray(self._translation[:2])
        self._yaw_offsets, self._prior = _offset_tables(params)
        self._yaw_neighbours = likelihood.yaw_neighbours(self._yaw_offsets)
        self._reach = params.max_range + float(np.linalg.norm(self._translation)) + 2.0
        n = params.particles
        self._best_score = np.zeros(n)
        self._best_offset = np.zeros((n, 3), dtype=np.int64)
        self._scratch = kernels.correlation_scratch(n, params.offsets_k)
        width = 2 * params.offsets_k + 1
        n_field = n if params.correlation == "field" else 0
        self._field_scores = np.zeros((n_field, len(self._yaw_offsets), width, width))
        self._refined = np.zeros((n, 3))
        n_pen = n if params.heading_sigma_deg is not None else 0
        self._yaw_penalty = np.zeros((n_pen, len(self._yaw_offsets)))
        self._support = np.ones(inputs.ranges.shape[1], dtype=np.int32)
        self._points = np.zeros((inputs.ranges.shape[1], 2), dtype=np.float64)
        self._z_min = -np.inf if params.z_min is None else params.z_min
        self._z_max = np.inf if params.z_max is None else params.z_max

        # --- state (everything below is in state_dict) --------------------------------
        self.rng = np.random.default_rng(params.seed)
        self.grid = TiledGrid(params.resolution, params.tile_size)
        self.particles = np.zeros((n, 3))
        self.log_weights = np.full(n, -np.log(n))
        self.poses = np.zeros((len(idx), 3))
        self.neff = np.full(len(idx), np.nan)
        self.n_points = np.zeros(len(idx), dtype=np.int32)
        self.scans_done = 0
        self.counters = dict.fromkeys(COUNTER_KEYS, 0)
        self.timings = dict.fromkeys(TIMING_KEYS, 0.0)
        self._last_rate = np.zeros(3)  # last good odometry velocity (m/s, m/s, rad/s)
        self._since_update = np.zeros(2)  # distance (m) and turn (rad) since last update
        # heading prior: reference (estimate yaw - odometry yaw), a leaky average (rad)
        self._heading_ref = np.zeros(1)
        self._still = False  # scratch: the current scan's odometry did not move

    # --- progress ----------------------------------------------------------------------
    @property
    def n_scans(self) -> int:
        """Scans this run processes (after stride and ``max_scans``)."""
        return int(self._scan_index.shape[0])

    @property
    def done(self) -> bool:
        return self.scans_done >= self.n_scans

    def run(
        self, max_scans: int | None = None, progress: Callable[[int], None] | None = None
    ) -> int:
        """Process up to ``max_scans`` more scans (None: all left); returns how many.

        ``progress(n)`` is called with the number of scans processed since its last call.
        """
        if max_scans is not None and max_scans < 0:
            raise ParameterError(f"max_scans must be >= 0, got {max_scans}")
        end = self.n_scans if max_scans is None else min(self.n_scans, self.scans_done + max_scans)
        start = self.scans_done
        reported = start
        for i in range(start, end):
            self._step(i)
            self.scans_done = i + 1
            if progress is not None and self.scans_done - reported >= 256:
                progress(self.scans_done - reported)
                reported = self.scans_done
        if progress is not None and self.scans_done > reported:
            progress(self.scans_done - reported)
        return end - start

    # --- one scan ----------------------------------------------------------------------
    def _step(self, i: int) -> None:
        p = self.params
        t0 = time.perf_counter()
        if i == 0:
            self.particles[:] = self._odo[0]
            self._since_update[:] = np.inf  # the first scan always builds the map
        else:
            inc = self._odometry_increment(i)
            self._still = bool(np.hypot(inc[0], inc[1]) < 1e-4 and abs(inc[2]) < 1e-5)
            self._since_update += (np.hypot(inc[0], inc[1]), abs(inc[2]))
            sigma = motion_noise_sigma(
                inc,
                p.noise_xy_frac,
                p.noise_yaw_frac,
                p.noise_yaw_per_m,
                p.noise_xy_floor,
                p.noise_yaw_floor,
                p.noise_xy_per_sqrt_m,
            )
            self.particles = predict(self.particles, inc, sigma, self.rng)
        t1 = time.perf_counter()
        self.timings["prediction"] += t1 - t0

        ranges = self.inputs.ranges[self._scan_index[i]]
        n_pts = kernels.scan_points_2d(
            ranges,
            self._directions,
            self._translation,
            p.min_range,
            p.max_range,
            self._z_min,
            self._z_max,
            self._points,
        )
        self.n_points[i] = n_pts
        if i > 0 and self._still:
            self.counters["stationary_scans"] += 1
        moved = self._since_update[0] >= p.update_distance or (
            self._since_update[1] >= p.update_yaw
        )
        if not moved:
            self.counters["skipped_updates"] += 1
            self.poses[i] = self._estimate()
            return
        if n_pts < p.min_points:
            self.counters["empty_scans"] += 1
            self.poses[i] = self._estimate()
            return
        points = self._points[:n_pts]
        if self.grid.n_tiles > 0:
            self._correlation_update(points, i)
        pose = self._estimate()
        self.poses[i] = pose
        if self.grid.n_tiles > 0:
            t2 = time.perf_counter()
            if self.neff[i] < p.neff_threshold * p.particles:
                idx = resample_indices(np.exp(self.log_weights), p.resampling, self.rng)
                self.particles = self.particles[idx]
                self.log_weights = np.full(p.particles, -np.log(p.particles))
                self.counters["resamples"] += 1
            self.timings["resampling"] += time.perf_counter() - t2
        t3 = time.perf_counter()
        self._map_scan(pose, points)
        if p.heading_sigma_deg is not None:
            gain = 1.0 - np.exp(-min(self._since_update[0], 1e6) / p.heading_distance)
            off = float(np.angle(np.exp(1j * (pose[2] - self._odo[i, 2]))))
            self._heading_ref[0] += gain * (off - self._heading_ref[0])
        self._since_update[:] = 0.0
        self.timings["mapping"] += time.perf_counter() - t3

    def _odometry_increment(self, i: int) -> np.ndarray:
        p = self.params
        inc = relative_motion(self._odo[i - 1], self._odo[i])
        dt = float(self._scan_t[i] - self._scan_t[i - 1]) * 1e-9
        speed = np.hypot(inc[0], inc[1]) / dt
        if not (speed <= p.max_speed and abs(inc[2]) / dt <= p.max_yaw_rate):
            self.counters["odometry_jumps"] += 1
            return self._last_rate * dt
        self._last_rate = inc / dt
        return inc

    def _correlation_update(self, points: np.ndarray, i: int) -> None:
        p = self.params
        g = self.grid
        t0 = time.perf_counter()
        support = self._support[: points.shape[0]]
        if p.correlation in ("known", "field"):
            ref = self._estimate()
            kernels.support_mask(
                ref, points, g.resolution, g.shift, g.table, g.ty0, g.tx0, g.pool, support
            )
        else:
            support[:] = 1
        if p.heading_sigma_deg is not None:
            err = np.angle(
                np.exp(1j * (self.particles[:, 2] - self._odo[i, 2] - self._heading_ref[0]))
            )
            sig = np.deg2rad(p.heading_sigma_deg)
            self._yaw_penalty[:] = (err[:, None] + self._yaw_offsets[None, :]) ** 2 / (2.0 * sig**2)
        if p.correlation == "field":
            self._correlate_field(points, support)
            t1 = time.perf_counter()
            if p.move_to_best:
                self.particles += self._refined
        else:
            kernels.correlate(
                self.particles,
                points,
                self._yaw_offsets,
                p.offsets_k,
                g.resolution,
                g.shift,
                g.table,
                g.ty0,
                g.tx0,
                g.pool,
                self._prior,
                support,
                self._best_score,
                self._best_offset,
                self._scratch,
                self._yaw_penalty,
            )
            t1 = time.perf_counter()
            if p.move_to_best:
                self.particles[:, :2] += self._best_offset[:, :2] * g.resolution
                self.particles[:, 2] += self._yaw_offsets[self._best_offset[:, 2]]
        log_softmax_update(self.log_weights, self._best_score, p.temperature)
        self.neff[i] = effective_sample_size(np.exp(self.log_weights))
        self.counters["updates"] += 1
        self.timings["correlation"] += t1 - t0
        self.timings["weighting"] += time.perf_counter() - t1

    def _correlate_field(self, points: np.ndarray, support: np.ndarray) -> None:
        """``likelihood.correlate_field`` on the window of the map this scan can reach."""
        p = self.params
        g = self.grid
        reach = float(np.sqrt((points**2).sum(axis=1).max())) if points.shape[0] else 0.0
        pad = p.offsets_k + 3  # cells: the offsets plus the bilinear neighbour
        lo = np.floor((self.particles[:, :2].min(axis=0) - reach) / g.resolution) - pad
        hi = np.ceil((self.particles[:, :2].max(axis=0) + reach) / g.resolution) + pad
        window = likelihood.field_window(
            (g.shift, g.table, g.ty0, g.tx0, g.pool),
            (int(lo[0]), int(lo[1]), int(hi[0]) + 1, int(hi[1]) + 1),
            g.resolution,
            p.field_sigma,
        )
        likelihood.correlate_field(
            self.particles,
            points,
            support,
            self._yaw_offsets,
            self._yaw_neighbours,
            p.offsets_k,
            g.resolution,
            window.field,
            window.ix0,
            window.iy0,
            self._prior,
            self._yaw_penalty,
            self._field_scores,
            self._best_score,
            self._best_offset,
            self._refined,
        )

    def _estimate(self) -> np.ndarray:
        """(3,) pose estimate: best particle, or weighted mean (circular mean of yaw)."""
        if self.params.map_update_from == "best":
            return self.particles[int(np.argmax(self.log_weights))].copy()
        w = np.exp(self.log_weights)
        w /= w.sum()
        ref = self.particles[int(np.argmax(w)), 2]
        dyaw = np.angle(np.exp(1j * (self.particles[:, 2] - ref)))
        return np.array([w @ self.particles[:, 0], w @ self.particles[:, 1], ref + float(w @ dyaw)])

    def _map_scan(self, pose: np.ndarray, points: np.ndarray) -> None:
        p = self.params
        g = self.grid
        r = self._reach
        g.reserve(pose[0] - r, pose[1] - r, pose[0] + r, pose[1] + r)
        self.counters["dropped_cells"] += kernels.update_map(
            pose,
            points,
            self._sensor_xy,
            g.resolution,
            g.shift,
            g.table,
            g.ty0,
            g.tx0,
            g.pool,
            g.n_tiles_arr,
            p.log_odds_hit,
            p.log_odds_free,
            p.log_odds_clamp,
            p.free_stop,
        )
        self.counters["map_updates"] += 1

    # --- results -----------------------------------------------------------------------
    def processed_ranges(self) -> np.ndarray:
        """(n, B) ranges of the scans processed so far (after stride)."""
        return self.inputs.ranges[self._scan_index[: self.scans_done]]

    def trajectory(self) -> Trajectory:
        """Poses of the scans processed so far (scan stamps)."""
        n = self.scans_done
        return Trajectory(self._scan_t[:n].copy(), self.poses[:n].copy())

    def odometry_at_scans(self) -> Trajectory:
        """The odometry interpolated at the processed scans' stamps."""
        n = self.scans_done
        return Trajectory(self._scan_t[:n].copy(), self._odo[:n].copy())

    def stats(self) -> dict[str, Any]:
        """Counters, N_eff statistics and time per stage (s)."""
        neff = self.neff[: self.scans_done]
        neff = neff[np.isfinite(neff)]
        out: dict[str, Any] = {
            "scans": self.n_scans,
            "scans_done": self.scans_done,
            **{k: int(v) for k, v in self.counters.items()},
            "neff": {
                "mean": float(neff.mean()) if neff.size else None,
                "min": float(neff.min()) if neff.size else None,
                "median": float(np.median(neff)) if neff.size else None,
                "p05": float(np.percentile(neff, 5)) if neff.size else None,
            },
            "timings_s": {k: float(v) for k, v in self.timings.items()},
            "map_tiles": self.grid.n_tiles,
            "map_bytes": self.grid.memory_bytes,
            "points_per_scan_mean": float(self.n_points[: self.scans_done].mean())
            if self.scans_done
            else 0.0,
        }
        return out

    def result(self) -> tuple[Trajectory, TiledGrid, dict[str, Any]]:
        """(trajectory so far, the grid, stats dict)."""
        return self.trajectory(), self.grid, self.stats()

    # --- state -------------------------------------------------------------------------
    def _fingerprint(self) -> np.ndarray:
        t = self._scan_t
        return np.array(
            [self.n_scans, t[0] if len(t) else 0, t[-1] if len(t) else 0, len(self.inputs.scan_t)],
            dtype=np.int64,
        )

    def state_dict(self) -> dict[str, np.ndarray]:
        """The whole state as numpy arrays (``np.savez`` stores it without pickling)."""
        d: dict[str, np.ndarray] = {
            "version": np.array(STATE_VERSION, dtype=np.int64),
            "params_json": np.array(self.params.model_dump_json()),
            "fingerprint": self._fingerprint(),
            "rng_state": np.array(json.dumps(self.rng.bit_generator.state)),
            "particles": self.particles.copy(),
            "log_weights": self.log_weights.copy(),
            "poses": self.poses[: self.scans_done].copy(),
            "neff": self.neff[: self.scans_done].copy(),
            "n_points": self.n_points[: self.scans_done].copy(),
            "scans_done": np.array(self.scans_done, dtype=np.int64),
            "counters": np.array([self.counters[k] for k in COUNTER_KEYS], dtype=np.int64),
            "timings": np.array([self.timings[k] for k in TIMING_KEYS]),
            "last_rate": self._last_rate.copy(),
            "since_update": self._since_update.copy(),
            "heading_ref": self._heading_ref.copy(),
        }
        d.update(self.grid.state_dict())
        return d

    def load_state_dict(self, d: dict[str, np.ndarray]) -> None:
        """Restore a ``state_dict`` taken from an engine with the same inputs and params."""
        if int(d["version"]) != STATE_VERSION:
            raise SlamError(f"engine state version {int(d['version'])}, expected {STATE_VERSION}")
        saved = RunParams.model_validate_json(str(d["params_json"]))
        if saved != self.params:
            raise ParameterError("engine state was saved with different run parameters")
        if not np.array_equal(d["fingerprint"], self._fingerprint()):
            raise SlamError("engine state was saved for different inputs (scan stamps differ)")
        n = int(d["scans_done"])
        if not 0 <= n <= self.n_scans or d["particles"].shape != self.particles.shape:
            raise SlamError("engine state is inconsistent with its inputs")
        self.rng.bit_generator.state = json.loads(str(d["rng_state"]))
        self.particles = np.array(d["particles"], dtype=np.float64)
        self.log_weights = np.array(d["log_weights"], dtype=np.float64)
        self.poses[:] = 0.0
        self.poses[:n] = d["poses"]
        self.neff[:] = np.nan
        self.neff[:n] = d["neff"]
        self.n_points[:] = 0
        self.n_points[:n] = d["n_points"]
        self.scans_done = n
        self.counters = {k: int(v) for k, v in zip(COUNTER_KEYS, d["counters"], strict=True)}
        self.timings = {k: float(v) for k, v in zip(TIMING_KEYS, d["timings"], strict=True)}
        self._last_rate = np.array(d["last_rate"], dtype=np.float64)
        self._since_update = np.array(d["since_update"], dtype=np.float64)
        if "heading_ref" in d:
            self._heading_ref = np.array(d["heading_ref"], dtype=np.float64)
        else:
            self._heading_ref = np.zeros(1)
        self.grid = TiledGrid.from_state_dict(d)

    def save_state(self, path: str | Path) -> Path:
        """Write the state to ``path`` (.npz) atomically: temp file, fsync, rename."""
        path = Path(path)
        fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as fh:
                np.savez(fh, **self.state_dict())  # type: ignore[arg-type]
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return path

    @classmethod
    def restore(cls, inputs: SlamInputs, params: RunParams, path: str | Path) -> SlamEngine:
        """A new engine over ``inputs`` and ``params`` with the state saved at ``path``."""
        engine = cls(inputs, params)
        with np.load(Path(path), allow_pickle=False) as data:
            engine.load_state_dict({k: data[k] for k in data.files})
        return engine
