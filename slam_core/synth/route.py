"""The car's drive: a random walk over the street grid, its lane geometry, speed and timing.

The walk never U-turns and is drawn node by node, so on a small grid it keeps coming
back to streets it has driven (what makes loop closure matter), and a shorter drive with
the same seed is the start of a longer one (up to braking for its end). The lane is the
walk's polyline offset to the right (right-hand traffic), with each 90-degree corner
filleted by a circular arc; the path is therefore made of exact lines and arcs and is
sampled finely in arc length s.

Speed along s: each street segment has its own cruise speed, turns are limited by
lateral acceleration, some intersections have a stop of several seconds, and forward and
backward passes bound acceleration and braking. With constant acceleration between
samples, dt = 2 ds / (v_i + v_{i+1}) is exact, so time follows in closed form.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from slam_core.errors import ParameterError
from slam_core.synth.config import SynthConfig
from slam_core.synth.world import City

DS_M = 0.05  # arc-length sampling of the path
_DIRECTIONS = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])  # E, N, W, S (index + 1 = left)


@dataclass(frozen=True)
class Primitive:
    """A line (curvature 0) or arc of the lane: start point, unwrapped heading, length."""

    x: float
    y: float
    heading: float
    length: float
    curvature: float
    cruise_mps: float


@dataclass(frozen=True)
class Drive:
    """A timed path. Path samples every DS_M metres of arc length s.

    ``s`` (N,) m; ``xy`` (N, 2) m and ``yaw`` (N,) rad (unwrapped) of the vehicle origin in
    the world frame. ``knot_t`` / ``knot_s`` (K,) map seconds since the drive's start to s
    (piecewise linear; a stop is two knots with equal s). ``stops`` (n, 2) [start time,
    duration] in s.
    """

    s: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    knot_t: np.ndarray
    knot_s: np.ndarray
    stops: np.ndarray
    duration_s: float

    def s_at(self, t: np.ndarray) -> np.ndarray:
        """(M,) arc length in metres at (M,) times in seconds since the start (clamped)."""
        return np.interp(t, self.knot_t, self.knot_s)

    def pose_at(self, t: np.ndarray) -> np.ndarray:
        """(M, 3) true vehicle poses [x, y, yaw] (m, rad) at (M,) times in seconds."""
        s = self.s_at(t)
        return np.column_stack(
            [np.interp(s, self.s, self.xy[:, 0]), np.interp(s, self.s, self.xy[:, 1]),
             np.interp(s, self.s, self.yaw)]
        )  # fmt: skip

    def wheel_travel_at(self, t: np.ndarray, wheel_base_m: float) -> np.ndarray:
        """(M, 2) distance rolled by the left and right wheel (m) since the start.

        For planar rolling without side slip, a wheel at lateral offset +-b/2 travels
        ds -+ (b/2) dyaw, so its travel is s -+ (b/2) (yaw - yaw_0).
        """
        s = self.s_at(t)
        turned = np.interp(s, self.s, self.yaw) - self.yaw[0]
        return np.column_stack([s - wheel_base_m / 2 * turned, s + wheel_base_m / 2 * turned])

    def speed_at(self, t: np.ndarray) -> np.ndarray:
        """(M,) speed in m/s (slope of the s(t) knots)."""
        v = np.diff(self.knot_s) / np.diff(self.knot_t)
        index = np.clip(np.searchsorted(self.knot_t, t, side="right") - 1, 0, len(v) - 1)
        return v[index]


def _walk(
    rng: np.random.Generator, city: City, length_m: float, config: SynthConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Nodes (n, 2) int grid indices visited, cruise speed per edge (n-1,), stop dwell per
    node (n,) (0 = no stop), and the start fraction along the first edge (1,). A city
    with a ``circuit`` is driven along it (the first heading must be east)."""
    nx, ny = len(city.street_x) - 1, len(city.street_y) - 1
    if city.circuit:
        node = np.array(city.circuit_start)
    else:
        node = np.array([int(rng.integers(0, nx)), int(rng.integers(0, ny + 1))])
    start_fraction = rng.uniform(0.25, 0.5, 1)
    heading = 0  # the drive starts eastwards, so the first pose has yaw 0
    nodes = [node.copy()]
    speeds: list[float] = []
    dwell = [0.0]
    travelled = 0.0
    side = (1 - config.straight_prob) / 2
    turn_weights = np.array([config.straight_prob, side, side])
    while True:
        nxt = node + _DIRECTIONS[heading]
        travelled += float(
            abs(city.street_x[nxt[0]] - city.street_x[node[0]])
            + abs(city.street_y[nxt[1]] - city.street_y[node[1]])
        )
        speeds.append(float(rng.uniform(config.speed_min_mps, config.speed_max_mps)))
        node = nxt
        nodes.append(node.copy())
        stop = rng.random() < config.stop_prob or (config.first_stop and len(nodes) == 2)
        dwell.append(float(rng.uniform(config.stop_min_s, config.stop_max_s)) if stop else 0.0)
        if travelled > length_m:
            break
        if city.circuit:
            heading = city.circuit[len(speeds) % len(city.circuit)]
            continue
        # Straight, left, right; never a U-turn, never off the grid.
        options = [heading, (heading + 1) % 4, (heading + 3) % 4]
        ok = np.array(
            [
                0 <= node[0] + _DIRECTIONS[h][0] <= nx and 0 <= node[1] + _DIRECTIONS[h][1] <= ny
                for h in options
            ]
        )
        weights = turn_weights * ok
        heading = options[int(rng.choice(3, p=weights / weights.sum()))]
    return np.array(nodes), np.array(speeds), np.array(dwell), start_fraction


def _primitives(
    city: City, nodes: np.ndarray, speeds: np.ndarray, dwell: np.ndarray,
    start_fraction: float, config: SynthConfig,
) -> tuple[list[Primitive], list[tuple[float, float]]]:  # fmt: skip
    """Lines and arcs of the lane, and stops as (s along the path, dwell seconds)."""
    points = np.column_stack([city.street_x[nodes[:, 0]], city.street_y[nodes[:, 1]]])
    units = np.diff(points, axis=0)
    units /= np.linalg.norm(units, axis=1, keepdims=True)
    right = np.column_stack([units[:, 1], -units[:, 0]])
    d, r_c = config.lane_offset_m, config.corner_radius_m
    prims: list[Primitive] = []
    stops: list[tuple[float, float]] = []
    heading = 0.0
    s = 0.0
    # Lane start on the first edge, in the right lane.
    cur = points[0] + start_fraction * (points[1] - points[0]) + d * right[0]
    for k in range(len(units)):
        u = units[k]
        node = points[k + 1]
        along_node = float((node - cur) @ u)  # distance from cur to the node's centre line
        last = k == len(units) - 1
        turn = 0.0 if last else float(u[0] * units[k + 1, 1] - u[1] * units[k + 1, 0])
        line_end = along_node - (r_c if turn != 0.0 else 0.0)
        if dwell[k + 1] > 0:
            cross_width = (
                city.width_x[nodes[k + 1, 0]] if u[0] != 0 else city.width_y[nodes[k + 1, 1]]
            )
            stop_at = along_node - max(cross_width / 2 + 3.0, r_c + 0.5)
            if stop_at > 0:
                stops.append((s + stop_at, float(dwell[k + 1])))
        prims.append(Primitive(cur[0], cur[1], heading, line_end, 0.0, float(speeds[k])))
        s += line_end
        cur = cur + line_end * u
        if last:
            break
        if turn != 0.0:
            # The centre line turns with radius r_c; the right lane, d to its right, with
            # r_c + d on a left turn and r_c - d on a right turn. Either way the arc
            # starts r_c before the node and ends on the next edge's lane line.
            radius = r_c + d if turn > 0 else r_c - d
            curvature = 1.0 / radius if turn > 0 else -1.0 / radius
            arc = radius * np.pi / 2
            cruise = float(min(speeds[k], speeds[k + 1]))
            prims.append(Primitive(cur[0], cur[1], heading, arc, curvature, cruise))
            s += arc
            heading += np.pi / 2 if turn > 0 else -np.pi / 2
            # Arc end: tangent point on the next lane line, radius past the corner vertex.
            cur = cur + radius * u + radius * units[k + 1]
    return prims, stops


def _sample(
    prims: list[Primitive],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Path samples every DS_M: s, xy (N, 2), yaw, curvature, cruise speed."""
    lengths = np.array([p.length for p in prims])
    starts = np.concatenate([[0.0], np.cumsum(lengths)])
    s = np.arange(0.0, starts[-1], DS_M)
    index = np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(prims) - 1)
    table = np.array([[p.x, p.y, p.heading, p.curvature, p.cruise_mps] for p in prims])
    x0, y0, h0, kappa, cruise = (table[index, i] for i in range(5))
    u = s - starts[index]
    yaw = h0 + kappa * u
    arc = kappa != 0.0
    safe = np.where(arc, kappa, 1.0)
    x = np.where(arc, x0 + (np.sin(yaw) - np.sin(h0)) / safe, x0 + u * np.cos(h0))
    y = np.where(arc, y0 - (np.cos(yaw) - np.cos(h0)) / safe, y0 + u * np.sin(h0))
    return s, np.column_stack([x, y]), yaw, kappa, cruise


@nb.njit(cache=True)
def _bound_speed(limit: np.ndarray, v0: float, accel: float, decel: float, ds: float) -> np.ndarray:
    """(N,) speeds under ``limit`` with |dv^2/ds| bounded by 2*accel and 2*decel."""
    v = limit.copy()
    v[0] = min(v[0], v0)
    for i in range(1, v.shape[0]):
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2.0 * accel * ds))
    for i in range(v.shape[0] - 2, -1, -1):
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2.0 * decel * ds))
    return v


def plan_drive(
    rng: np.random.Generator, city: City, duration_s: float, config: SynthConfig
) -> Drive:
    """A drive of at least ``duration_s`` seconds over ``city``'s streets.

    The route is drawn long enough to last even at top speed all the way, then cut.
    """
    if duration_s <= 0:
        raise ParameterError(f"duration must be positive, got {duration_s}")
    length = duration_s * config.speed_max_mps + 300.0
    nodes, speeds, dwell, start_fraction = _walk(rng, city, length, config)
    prims, stops = _primitives(city, nodes, speeds, dwell, float(start_fraction[0]), config)
    s, xy, yaw, kappa, cruise = _sample(prims)
    limit = np.minimum(cruise, np.sqrt(config.lateral_accel_mps2 / np.maximum(np.abs(kappa), 1e-9)))
    stop_index = np.round(np.array([st[0] for st in stops]) / DS_M).astype(np.int64)
    stop_dwell = np.array([st[1] for st in stops])
    keep = stop_index < len(s) - 1
    stop_index, stop_dwell = stop_index[keep], stop_dwell[keep]
    limit[stop_index] = 0.0
    v = _bound_speed(limit, config.initial_speed_mps, config.accel_mps2, config.decel_mps2, DS_M)

    dt = 2.0 * DS_M / np.maximum(v[:-1] + v[1:], 1e-9)
    t_moving = np.concatenate([[0.0], np.cumsum(dt)])
    # Each stop holds s for its dwell: knot (t_i, s_i) then (t_i + dwell, s_i).
    extra = np.zeros(len(s))
    extra[stop_index + 1] = stop_dwell
    t = t_moving + np.cumsum(extra)
    knot_t = np.concatenate([t, t[stop_index] + stop_dwell])
    knot_s = np.concatenate([s, s[stop_index]])
    order = np.argsort(knot_t, kind="stable")
    knot_t, knot_s = knot_t[order], knot_s[order]
    if knot_t[-1] < duration_s:
        raise ParameterError("route too short for the duration (increase speed_max_mps)")
    stops_table = np.column_stack([t[stop_index], stop_dwell])
    stops_table = stops_table[stops_table[:, 0] < duration_s]
    return Drive(s, xy, yaw, knot_t, knot_s, stops_table, float(duration_s))
