"""The gyro bias checked against the loop-closed graph, with the gyro's own noise.

The back end fits the gyro's bias to the filter's heading (``posegraph_odometry``). That
is right to a deg/h or so while the filter's map holds its heading, and badly wrong when
it does not: a filter that lost its heading on one drive gave -1.7 deg/h for a true +8.6,
and the loop-closed map bent by metres. The loops themselves see a wrong bias, but only
through a chain as stiff as the gyro really is: the chain the back end solves on has
loose yaw steps (0.01 deg per keyframe, ten times a fibre-optic gyro's noise) so that the
loops can absorb what the constant bias does not model, and on it the cost is flat in the
bias. So the check rebuilds the chain with yaw steps from the gyro's angle random walk
(measured where the vehicle stands still: ``still_heading_noise``), profiles the graph's
cost over the bias (each bias: the odometry re-integrated, the graph solved from the
loop-closed poses, loops under their robust kernel), and takes the profile's minimum
instead of the filter's fit only when the fit is rejected by a likelihood-ratio test
(the cost at the fit exceeds the minimum by more than a chi-square quantile, 1 degree of
freedom). Near the truth the profile is no better than the fit (the gyro's heading
wanders around any constant), so the fit stands unless the graph disproves it.

Poses (K, 3) [x, y, yaw] world, m and rad; stamps (K,) s; bias rad/s.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize_scalar

from slam_core import posegraph as pg
from slam_core import se2
from slam_core.posegraph_odometry import calibrated_odometry
from slam_core.trajectory import per_second_motion

# chi-square quantile, 1 degree of freedom, 0.999
CHI2_1DOF_999 = 10.83
DEG_H = math.radians(1.0) / 3600.0  # rad/s per deg/h
# Whole seconds standing still needed to measure the gyro: as many as the profile needs to
# call it good, so every log that gets the good-gyro settings gets its bias checked (at 10,
# a drive whose stops added up to 8 s kept a fit 18 deg/h off: bench/RESULTS.md, session 11)
MIN_STILL_S = 5


@dataclass(frozen=True)
class BiasCheckParams:
    """Settings of the check: the profile's search (deg/h either side of the fit, its
    tolerance, and how many times it may move on), the test's threshold, the chain's yaw
    noise per unit of turn (on top of the random walk) and the still seconds needed to
    measure the gyro's noise."""

    search_deg_h: float = 25.0
    tolerance_deg_h: float = 0.3
    windows: int = 4  # the search moves on while its minimum is on the window's edge
    threshold: float = CHI2_1DOF_999
    yaw_frac: float = 0.001
    min_still_s: int = MIN_STILL_S


@dataclass(frozen=True)
class BiasCheck:
    """The fitted and the profile's bias (rad/s), the cost difference between them and
    whether the profile's replaced the fit; the gyro noise used (rad/sqrt(s)), the graph
    solves and seconds the check took."""

    fitted: float
    profiled: float
    cost_difference: float
    replaced: bool
    noise: float
    solves: int = 0
    seconds: float = 0.0

    @property
    def bias(self) -> float:
        return self.profiled if self.replaced else self.fitted

    def as_dict(self) -> dict[str, object]:
        return {
            "gyro_bias_fitted_deg_h": round(self.fitted / DEG_H, 4),
            "gyro_bias_profiled_deg_h": round(self.profiled / DEG_H, 4),
            "gyro_bias_cost_difference": round(self.cost_difference, 3),
            "gyro_bias_replaced": self.replaced,
            "gyro_noise_rad_sqrt_s": float(f"{self.noise:.4g}"),
            "gyro_bias_check_solves": self.solves,
            "gyro_bias_check_seconds": round(self.seconds, 3),
        }


def still_heading_noise(t_ns: np.ndarray, poses: np.ndarray, min_still_s: int) -> float | None:
    """The gyro's angle random walk (rad/sqrt(s)) from the odometry ``poses`` (N, 3) at
    ``t_ns`` (N,): the spread of its heading change over the whole seconds the vehicle
    stood still (the bias's share is the same every second, so the spread is the noise);
    ``None`` with fewer than ``min_still_s`` such seconds."""
    distance, turn = per_second_motion(t_ns, poses)
    turn = turn[distance < 1e-6]
    if turn.size < max(2, min_still_s):
        return None
    return float(np.std(turn, ddof=1))


def check_bias(
    odometry: np.ndarray,
    t_s: np.ndarray,
    scale: float,
    fitted: float,
    chain: Callable[[np.ndarray], pg.Edges],
    loops: pg.Edges,
    start: np.ndarray,
    noise: float,
    phi: float,
    p: BiasCheckParams,
) -> BiasCheck:
    """The bias of ``odometry`` (K, 3, uncalibrated) checked against the ``loops`` (loop
    edges only) from the graph solved at ``start`` (K, 3); ``fitted`` rad/s the filter's
    fit, ``scale`` the odometry's distance scale, ``chain`` the back end's odometry edges
    of a calibrated odometry (their yaw noise is replaced by the gyro's), ``noise`` the
    gyro's angle random walk, ``phi`` the loops' DCS parameter."""
    began = time.perf_counter()
    dt = np.diff(np.asarray(t_s, dtype=np.float64))
    x0 = np.asarray(start, dtype=np.float64)
    solves = [0]

    def cost(delta_deg_h: float) -> float:
        solves[0] += 1
        # every bias solved from the same start, so the profile does not depend on the
        # order the search visits it in
        odo = calibrated_odometry(odometry, t_s, scale, fitted + delta_deg_h * DEG_H)
        edges = chain(odo)
        _gyro_yaw_noise(edges, odo, dt, noise, p.yaw_frac)
        edges.extend(loops.i, loops.j, loops.z, loops.info, pg.LOOP)
        return _robust_cost(pg.solve(x0, edges, phi), edges, phi)

    at_fit = cost(0.0)
    centre, best, value = 0.0, 0.0, at_fit
    for _ in range(p.windows):
        found = minimize_scalar(
            cost,
            bounds=(centre - p.search_deg_h, centre + p.search_deg_h),
            method="bounded",
            options={"xatol": p.tolerance_deg_h},
        )
        if float(found.fun) < value:
            best, value = float(found.x), float(found.fun)
        # a minimum on the window's edge: the bias is further out, search on from there
        if abs(abs(float(found.x) - centre) - p.search_deg_h) > 2.0 * p.tolerance_deg_h:
            break
        centre = float(found.x)
    difference = max(0.0, at_fit - value)
    profiled = fitted + best * DEG_H
    replaced = difference > p.threshold
    return BiasCheck(
        fitted, profiled, difference, replaced, noise, solves[0], time.perf_counter() - began
    )


def _gyro_yaw_noise(
    edges: pg.Edges, odo: np.ndarray, dt: np.ndarray, noise: float, yaw_frac: float
) -> None:
    """The odometry edges' (k -> k + 1, in order) yaw information set to the gyro's random
    walk over each step's duration ``dt`` (K - 1,), plus ``yaw_frac`` of its turn."""
    turn = np.abs(se2.between(odo[:-1], odo[1:])[:, 2])
    syaw = np.maximum(noise * np.sqrt(np.maximum(dt, 0.0)) + yaw_frac * turn, 1e-6)
    sel = np.nonzero(edges.kind == pg.ODOMETRY)[0]
    edges.info[sel, 2, :] = 0.0
    edges.info[sel, :, 2] = 0.0
    edges.info[sel, 2, 2] = 1.0 / syaw[edges.i[sel]] ** 2


def _robust_cost(x: np.ndarray, edges: pg.Edges, phi: float) -> float:
    """The graph's chi-square at ``x``, loops under DCS (as switchable constraints:
    ``s^2 chi2 + phi (1 - s)^2``)."""
    chi2, s = pg.dcs_scales(x, edges, phi)
    return float(np.where(edges.robust, s * s * chi2 + phi * (1.0 - s) ** 2, chi2).sum())
