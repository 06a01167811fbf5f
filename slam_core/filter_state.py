"""The particle filter's whole state: one dataclass, checkpointed by iterating its fields.

Each field says how it is stored (``_stored``): an array as it is, a per-scan array up to
the scans done, a counter, named values in a fixed key order, the random generator's
state as JSON, or the grid's own entries. ``state_dict`` and ``load`` walk the fields, so a
new field is one line here and old checkpoints keep restoring (a field marked
``optional`` restores to its initial value when a checkpoint predates it). The keys and
dtypes are those of the checkpoints of version 1 (``tests/data/engine_state_v1.npz``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, fields
from typing import Any, Literal

import numpy as np

from slam_core.config import RunParams
from slam_core.grid import TiledGrid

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

Storage = Literal["array", "per_scan", "count", "named", "rng", "grid"]


def _stored(
    how: Storage,
    key: str | None = None,
    *,
    names: tuple[str, ...] = (),
    kind: type = float,
    fill: float = 0.0,
    optional: bool = False,
) -> Any:
    """A dataclass field stored ``how`` under ``key`` (default: the field's name); ``names``
    and ``kind``: the keys and value type of a ``named`` field."""
    meta = {"how": how, "key": key, "names": names, "kind": kind, "fill": fill}
    return field(metadata={**meta, "optional": optional})


@dataclass
class FilterState:
    """Particles, weights, the map, the per-scan results and the running quantities.

    particles: (N, 3) [x, y, yaw] world frame, m and rad; log_weights: (N,) normalised;
    poses (S, 3), neff (S,), n_points (S,): per processed scan (S after stride and
    ``max_scans``); last_rate: (3,) last good odometry velocity (m/s, m/s, rad/s);
    since_update: (2,) distance (m) and turn (rad) since the last update; heading_ref:
    (1,) the heading prior's reference, a leaky average of estimate minus odometry yaw;
    odo_scale: (1,) the odometry's distance scale (``scale_distance``); update_pose: (3,)
    the estimate at the last update; odo_since_update: (3,) the odometry's motion since
    then, in that update's odometry frame (m, m, rad), before the scale.
    """

    rng: np.random.Generator = _stored("rng", "rng_state")
    particles: np.ndarray = _stored("array")
    log_weights: np.ndarray = _stored("array")
    poses: np.ndarray = _stored("per_scan")
    neff: np.ndarray = _stored("per_scan", fill=np.nan)
    n_points: np.ndarray = _stored("per_scan")
    scans_done: int = _stored("count")
    counters: dict[str, int] = _stored("named", names=COUNTER_KEYS, kind=int)
    timings: dict[str, float] = _stored("named", names=TIMING_KEYS)
    last_rate: np.ndarray = _stored("array")
    since_update: np.ndarray = _stored("array")
    heading_ref: np.ndarray = _stored("array", optional=True)  # not in the first checkpoints
    odo_scale: np.ndarray = _stored("array", optional=True)  # nor these (session 5)
    update_pose: np.ndarray = _stored("array", optional=True)
    odo_since_update: np.ndarray = _stored("array", optional=True)
    grid: TiledGrid = _stored("grid")

    @classmethod
    def initial(cls, params: RunParams, n_scans: int) -> FilterState:
        n = params.particles
        return cls(
            rng=np.random.default_rng(params.seed),
            particles=np.zeros((n, 3)),
            log_weights=np.full(n, -math.log(n)),
            poses=np.zeros((n_scans, 3)),
            neff=np.full(n_scans, np.nan),
            n_points=np.zeros(n_scans, dtype=np.int32),
            scans_done=0,
            counters=dict.fromkeys(COUNTER_KEYS, 0),
            timings=dict.fromkeys(TIMING_KEYS, 0.0),
            last_rate=np.zeros(3),
            since_update=np.zeros(2),
            heading_ref=np.zeros(1),
            odo_scale=np.ones(1),
            update_pose=np.zeros(3),
            odo_since_update=np.zeros(3),
            grid=TiledGrid(params.resolution, params.tile_size),
        )

    def state_dict(self) -> dict[str, np.ndarray]:
        """Every field as numpy arrays (``np.savez`` stores them without pickling)."""
        out: dict[str, np.ndarray] = {}
        for f in fields(self):
            how, key = f.metadata["how"], f.metadata["key"] or f.name
            value = getattr(self, f.name)
            if how == "rng":
                out[key] = np.array(json.dumps(value.bit_generator.state))
            elif how == "array":
                out[key] = value.copy()
            elif how == "per_scan":
                out[key] = value[: self.scans_done].copy()
            elif how == "count":
                out[key] = np.array(value, dtype=np.int64)
            elif how == "named":
                dtype = np.int64 if f.metadata["kind"] is int else np.float64
                out[key] = np.array([value[k] for k in f.metadata["names"]], dtype=dtype)
            else:
                out.update(value.state_dict())
        return out

    def load(self, d: dict[str, np.ndarray]) -> None:
        """Take every field from ``d`` (a ``state_dict``, checked by the caller); per-scan
        arrays keep their length, the scans not done yet at their initial value."""
        n = int(d["scans_done"])
        for f in fields(self):
            how, key = f.metadata["how"], f.metadata["key"] or f.name
            if f.metadata["optional"] and key not in d:
                continue  # keeps the initial value
            current = getattr(self, f.name)
            if how == "rng":
                current.bit_generator.state = json.loads(str(d[key]))
            elif how == "array":
                setattr(self, f.name, np.array(d[key], dtype=np.float64))
            elif how == "per_scan":
                current[:] = f.metadata["fill"]
                current[:n] = d[key]
            elif how == "count":
                setattr(self, f.name, int(d[key]))
            elif how == "named":
                kind, names = f.metadata["kind"], f.metadata["names"]
                setattr(self, f.name, {k: kind(v) for k, v in zip(names, d[key], strict=True)})
            else:
                setattr(self, f.name, TiledGrid.from_state_dict(d))
