"""Resumable particle-filter SLAM engine.

The engine runs over the lidar scans of a dataset (every ``scan_stride``-th one) and keeps
its whole state in numpy arrays, so a worker can run a range of scans, save the state,
and another process can restore it and go on: the result is bit for bit the result of the
uninterrupted run.

Per scan ``i`` (odometry pose ``o_i``, the dead-reckoned trajectory at the scan stamp):

1. prediction: the body-frame increment ``u = o_{i-1}^{-1} o_i`` (an encoder jump, i.e. a
   step faster than ``max_speed`` / ``max_yaw_rate``, is replaced by the last good
   velocity) plus Gaussian noise in proportion to ``|u|`` moves every particle; with
   ``scale_distance`` its translation is first multiplied by an online odometry scale, a
   leaky average over that many metres of the estimate's displacement between two
   updates along the odometry's direction of travel over the odometry's distance;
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

The engine is the driver: the state it advances is a ``FilterState``
(``slam_core.filter_state``: particles, weights, map, per-scan results, checkpointed by
iterating its fields) and the scoring of a scan an ``ObservationModel``
(``slam_core.observation``: offset tables, scratch, the two correlation models).

Public API (used by the worker service): ``SlamEngine(inputs, params)``, ``n_scans``,
``scans_done``, ``done``, ``run(max_scans, progress)``, ``state_dict()``,
``load_state_dict(d)``, ``save_state(path)``, ``SlamEngine.restore(inputs, params, path)``,
``result()``.
"""

from __future__ import annotations

import math
import os
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from slam_core import fpmath, kernels
from slam_core.calibration import Extrinsic
from slam_core.config import RunParams
from slam_core.errors import GeometryError, ParameterError, SlamError
from slam_core.filter_state import STATE_VERSION, FilterState
from slam_core.grid import TiledGrid
from slam_core.observation import ObservationModel
from slam_core.particle_filter import (
    effective_sample_size,
    log_softmax_update,
    motion_noise_sigma,
    predict,
    resample_indices,
)
from slam_core.se2 import compose, relative_motion, wrap
from slam_core.trajectory import Trajectory

# The online odometry scale (``scale_distance``): steps shorter than this (m) between two
# updates are not used, and the scale stays within these bounds (wheel sizes are known to
# a few per cent at worst).
SCALE_MIN_STEP_M = 0.2
SCALE_BOUNDS = (0.95, 1.05)


@dataclass(frozen=True)
class SlamInputs:
    """What the engine consumes, already read from a dataset.

    scan_t: (S,) int64 UNIX ns stamps of the lidar scans, increasing.
    ranges: (S, B) float32 ranges in metres (0 = no return).
    beam_angles: (B,) float64 beam angles in the lidar frame (rad, from x towards y).
    lidar_extrinsic: pose of the lidar in the vehicle frame (``p_v = R p_l + T``).
    odometry: dead-reckoned vehicle trajectory (any source), interpolated at scan stamps.
    gyro_noise: the angle random walk (rad/sqrt(s)) of the gyro in that odometry, measured
    on its own samples (``motion.gyro_white_noise``), None when unknown.
    """

    scan_t: np.ndarray
    ranges: np.ndarray
    beam_angles: np.ndarray
    lidar_extrinsic: Extrinsic
    odometry: Trajectory
    meta: dict[str, Any] = field(default_factory=dict)
    gyro_noise: float | None = None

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
        # every scan's odometry step at once: the same floats as one call per scan (numpy's
        # float64 sin and cos agree on arrays and scalars), without its per-call cost
        self._odo_steps = relative_motion(self._odo[:-1], self._odo[1:])
        self._odo_steps.flags.writeable = False
        self._directions = inputs.beam_directions()
        self._translation = np.asarray(inputs.lidar_extrinsic.translation, dtype=np.float64)
        self._sensor_xy = np.ascontiguousarray(self._translation[:2])
        self._reach = params.max_range + float(np.linalg.norm(self._translation)) + 2.0
        self.obs = ObservationModel(params, inputs.ranges.shape[1])
        self._points = np.zeros((inputs.ranges.shape[1], 2), dtype=np.float64)
        self._z_min = -np.inf if params.z_min is None else params.z_min
        self._z_max = np.inf if params.z_max is None else params.z_max

        self.state = FilterState.initial(params, len(idx))  # all that state_dict holds
        self._still = False  # scratch: the current scan's odometry did not move

    # --- progress ----------------------------------------------------------------------
    @property
    def n_scans(self) -> int:
        """Scans this run processes (after stride and ``max_scans``)."""
        return int(self._scan_index.shape[0])

    @property
    def done(self) -> bool:
        return self.state.scans_done >= self.n_scans

    # The parts of the state the stages read (the rest through ``state``).
    @property
    def scans_done(self) -> int:
        return self.state.scans_done

    @property
    def particles(self) -> np.ndarray:
        return self.state.particles

    @property
    def poses(self) -> np.ndarray:
        return self.state.poses

    @property
    def grid(self) -> TiledGrid:
        return self.state.grid

    def run(
        self, max_scans: int | None = None, progress: Callable[[int], None] | None = None
    ) -> int:
        """Process up to ``max_scans`` more scans (None: all left); returns how many.

        ``progress(n)`` is called with the number of scans processed since its last call.
        """
        if max_scans is not None and max_scans < 0:
            raise ParameterError(f"max_scans must be >= 0, got {max_scans}")
        end = (
            self.n_scans
            if max_scans is None
            else min(self.n_scans, self.state.scans_done + max_scans)
        )
        start = self.state.scans_done
        reported = start
        for i in range(start, end):
            self._step(i)
            self.state.scans_done = i + 1
            if progress is not None and self.state.scans_done - reported >= 256:
                progress(self.state.scans_done - reported)
                reported = self.state.scans_done
        if progress is not None and self.state.scans_done > reported:
            progress(self.state.scans_done - reported)
        return end - start

    # --- one scan ----------------------------------------------------------------------
    def _step(self, i: int) -> None:
        p = self.params
        t0 = time.perf_counter()
        if i == 0:
            self.state.particles[:] = self._odo[0]
            self.state.since_update[:] = np.inf  # the first scan always builds the map
        else:
            inc = self._odometry_increment(i)
            self._still = bool(np.hypot(inc[0], inc[1]) < 1e-4 and abs(inc[2]) < 1e-5)
            self.state.since_update += (np.hypot(inc[0], inc[1]), abs(inc[2]))
            if p.scale_distance is not None:
                self.state.odo_since_update = compose(self.state.odo_since_update, inc)
                inc = inc * (self.state.odo_scale[0], self.state.odo_scale[0], 1.0)
            sigma = motion_noise_sigma(
                inc,
                p.noise_xy_frac,
                p.noise_yaw_frac,
                p.noise_yaw_per_m,
                p.noise_xy_floor,
                p.noise_yaw_floor,
                p.noise_xy_per_sqrt_m,
            )
            self.state.particles = predict(self.state.particles, inc, sigma, self.state.rng)
        t1 = time.perf_counter()
        self.state.timings["prediction"] += t1 - t0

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
        self.state.n_points[i] = n_pts
        if i > 0 and self._still:
            self.state.counters["stationary_scans"] += 1
        moved = self.state.since_update[0] >= p.update_distance or (
            self.state.since_update[1] >= p.update_yaw
        )
        if not moved:
            self.state.counters["skipped_updates"] += 1
            self.state.poses[i] = self._estimate()
            return
        if n_pts < p.min_points:
            self.state.counters["empty_scans"] += 1
            self.state.poses[i] = self._estimate()
            return
        points = self._points[:n_pts]
        if self.state.grid.n_tiles > 0:
            self._correlation_update(points, i)
        pose = self._estimate()
        self.state.poses[i] = pose
        if self.state.grid.n_tiles > 0:
            t2 = time.perf_counter()
            if self.state.neff[i] < p.neff_threshold * p.particles:
                idx = resample_indices(
                    fpmath.exp(self.state.log_weights), p.resampling, self.state.rng
                )
                self.state.particles = self.state.particles[idx]
                self.state.log_weights = np.full(p.particles, -math.log(p.particles))
                self.state.counters["resamples"] += 1
            self.state.timings["resampling"] += time.perf_counter() - t2
        t3 = time.perf_counter()
        self._map_scan(pose, points)
        if p.heading_sigma_deg is not None:
            gain = 1.0 - math.exp(-min(self.state.since_update[0], 1e6) / p.heading_distance)
            off = float(wrap(pose[2] - self._odo[i, 2]))
            self.state.heading_ref[0] += gain * (off - self.state.heading_ref[0])
        if p.scale_distance is not None:
            self._update_scale(pose, p.scale_distance)
        self.state.since_update[:] = 0.0
        self.state.timings["mapping"] += time.perf_counter() - t3

    def _odometry_increment(self, i: int) -> np.ndarray:
        p = self.params
        inc = self._odo_steps[i - 1]
        dt = float(self._scan_t[i] - self._scan_t[i - 1]) * 1e-9
        speed = np.hypot(inc[0], inc[1]) / dt
        if not (speed <= p.max_speed and abs(inc[2]) / dt <= p.max_yaw_rate):
            self.state.counters["odometry_jumps"] += 1
            return self.state.last_rate * dt
        self.state.last_rate = inc / dt
        return inc

    def _update_scale(self, pose: np.ndarray, distance: float) -> None:
        """The odometry scale follows the estimate's own motion since the last update: its
        displacement along the odometry's direction of travel over the odometry's distance.
        Where the scan leaves the along-street position free the estimate moves by exactly
        scale x odometry and the scale stays; only corrections move it."""
        st = self.state
        rel = st.odo_since_update
        dist = float(np.hypot(rel[0], rel[1]))
        if dist >= SCALE_MIN_STEP_M:  # a turn on the spot says nothing about distance
            c, s = np.cos(st.update_pose[2]), np.sin(st.update_pose[2])
            along = np.array([c * rel[0] - s * rel[1], s * rel[0] + c * rel[1]]) / dist
            ratio = float((pose[:2] - st.update_pose[:2]) @ along) / dist
            gain = 1.0 - math.exp(-dist / distance)
            scale = st.odo_scale[0] + gain * (ratio - st.odo_scale[0])
            st.odo_scale[0] = min(max(scale, SCALE_BOUNDS[0]), SCALE_BOUNDS[1])
        st.update_pose = pose.copy()
        st.odo_since_update = np.zeros(3)

    def _correlation_update(self, points: np.ndarray, i: int) -> None:
        p = self.params
        state = self.state
        t0 = time.perf_counter()
        support = self.obs.supported(self._estimate(), points, state.grid)
        if p.heading_sigma_deg is not None:
            err = wrap(state.particles[:, 2] - self._odo[i, 2] - state.heading_ref[0])
            self.obs.penalise_heading(err, p.heading_sigma_deg)
        self.obs.correlate(state.particles, points, support, state.grid)
        t1 = time.perf_counter()
        if p.move_to_best:
            self.obs.move_to_best(state.particles, state.grid.resolution)
        log_softmax_update(state.log_weights, self.obs.best_score, p.temperature)
        state.neff[i] = effective_sample_size(fpmath.exp(state.log_weights))
        state.counters["updates"] += 1
        state.timings["correlation"] += t1 - t0
        state.timings["weighting"] += time.perf_counter() - t1

    def _estimate(self) -> np.ndarray:
        """(3,) pose estimate: best particle, or weighted mean (circular mean of yaw)."""
        if self.params.map_update_from == "best":
            return self.state.particles[int(np.argmax(self.state.log_weights))].copy()
        w = fpmath.exp(self.state.log_weights)
        w /= w.sum()
        ref = self.state.particles[int(np.argmax(w)), 2]
        dyaw = wrap(self.state.particles[:, 2] - ref)
        return np.array(
            [w @ self.state.particles[:, 0], w @ self.state.particles[:, 1], ref + float(w @ dyaw)]
        )

    def _map_scan(self, pose: np.ndarray, points: np.ndarray) -> None:
        p = self.params
        g = self.state.grid
        r = self._reach
        g.reserve(pose[0] - r, pose[1] - r, pose[0] + r, pose[1] + r)
        self.state.counters["dropped_cells"] += kernels.update_map(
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
        self.state.counters["map_updates"] += 1

    # --- results -----------------------------------------------------------------------
    def processed_ranges(self) -> np.ndarray:
        """(n, B) ranges of the scans processed so far (after stride)."""
        return self.inputs.ranges[self._scan_index[: self.state.scans_done]]

    def trajectory(self) -> Trajectory:
        """Poses of the scans processed so far (scan stamps)."""
        n = self.state.scans_done
        return Trajectory(self._scan_t[:n].copy(), self.state.poses[:n].copy())

    def odometry_at_scans(self) -> Trajectory:
        """The odometry interpolated at the processed scans' stamps."""
        n = self.state.scans_done
        return Trajectory(self._scan_t[:n].copy(), self._odo[:n].copy())

    def stats(self) -> dict[str, Any]:
        """Counters, N_eff statistics and time per stage (s)."""
        neff = self.state.neff[: self.state.scans_done]
        neff = neff[np.isfinite(neff)]
        out: dict[str, Any] = {
            "scans": self.n_scans,
            "scans_done": self.state.scans_done,
            **{k: int(v) for k, v in self.state.counters.items()},
            "neff": {
                "mean": float(neff.mean()) if neff.size else None,
                "min": float(neff.min()) if neff.size else None,
                "median": float(np.median(neff)) if neff.size else None,
                "p05": float(np.percentile(neff, 5)) if neff.size else None,
            },
            "timings_s": {k: float(v) for k, v in self.state.timings.items()},
            "odo_scale": float(self.state.odo_scale[0]),
            "map_tiles": self.state.grid.n_tiles,
            "map_bytes": self.state.grid.memory_bytes,
            "points_per_scan_mean": float(self.state.n_points[: self.state.scans_done].mean())
            if self.state.scans_done
            else 0.0,
        }
        return out

    def result(self) -> tuple[Trajectory, TiledGrid, dict[str, Any]]:
        """(trajectory so far, the grid, stats dict)."""
        return self.trajectory(), self.state.grid, self.stats()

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
        }
        d.update(self.state.state_dict())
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
        if not 0 <= n <= self.n_scans or d["particles"].shape != self.state.particles.shape:
            raise SlamError("engine state is inconsistent with its inputs")
        self.state.load(d)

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
