"""The seed paper's method in plain numpy: the ratio anchor of the speed benchmarks.

Schaller's particle filter SLAM as the paper describes it (PAPER.md): 50 particles, 1 m
cells, every 5th scan; differential-drive prediction from the odometry with noise
proportional to the motion; the correlation of each particle's scan with the map (the
count of scan points on occupied cells) over a 9 x 9 grid of cell offsets, the particle
moved to its best offset; softmax weights; stratified resampling when N_eff < 0.2 N; the
log-odds map updated from the best particle along each beam. Plain numpy throughout, no
compiled kernels: what the project's engine is measured against.

It comes written two ways, and the speed benchmarks time and print both:

- ``loops``: as the paper wrote it. A Python loop over the particles, each correlated
  over the 9 x 9 offsets by a double loop with numpy over the scan's points inside (the
  course's ``mapCorrelation``), and the map updated by one Bresenham ray per beam (the
  paper's "Bresenham 2D ray tracing"). The paper names the missing vectorization as the
  reason its run took 1 h 13 min (PAPER.md, conclusion).
- ``vectorized``: the same filter with particles, offsets and beams in one numpy
  expression, and the rays sampled at half-cell steps instead of Bresenham: a rewrite
  faster than the paper's code, the anchor of every ratio before session 14.

    .venv/bin/python bench/paper_reference.py DRIVE [--seconds 120] [--style loops]

prints particle-scans per second on the first ``--seconds`` of the drive.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from slam_core.io.dataset import Dataset, open_dataset
from slam_core.lidar import points_in_vehicle, valid_mask
from slam_core.motion import odometry_of

STYLES = ("loops", "vectorized")

Cells = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class PaperSettings:
    particles: int = 50
    resolution: float = 1.0
    scan_stride: int = 5
    offsets_k: int = 4  # 9 x 9 cells
    log_odds: float = float(np.log(4.0))
    clamp: float = 100.0
    temperature: float = 1.0
    min_range: float = 2.0
    max_range: float = 75.0
    map_half_m: float = 1500.0
    style: str = "loops"


def run_paper_method(dataset: Dataset, seconds: float, s: PaperSettings, seed: int = 0) -> dict:
    """Run the reference on the first ``seconds`` of the drive; returns counts and time."""
    if s.style not in STYLES:
        raise ValueError(f"style must be one of {STYLES}, not {s.style!r}")
    rng = np.random.default_rng(seed)
    odo = odometry_of(dataset)
    t_end = dataset.lidar_t[0] + int(seconds * 1e9)
    scans = np.flatnonzero(dataset.lidar_t <= t_end)[:: s.scan_stride]
    poses_odo = odo.interpolate(dataset.lidar_t[scans])
    angles = dataset.beam_angles()
    ext = dataset.calibration.vehicle_to_lidar
    n_cells = int(2 * s.map_half_m / s.resolution)
    log_odds = np.zeros((n_cells, n_cells), np.float32)
    offsets = np.arange(-s.offsets_k, s.offsets_k + 1) * s.resolution
    particles = np.tile(poses_odo[0], (s.particles, 1))
    weights = np.full(s.particles, 1.0 / s.particles)
    correlate, map_scan = (
        (correlate_loops, map_scan_bresenham)
        if s.style == "loops"
        else (correlate_vectorized, map_scan_half_cells)
    )

    def cells(xy: np.ndarray) -> np.ndarray:
        return np.clip(((xy + s.map_half_m) / s.resolution).astype(np.int64), 0, n_cells - 1)

    began = time.perf_counter()
    for k, i in enumerate(scans):
        ranges = dataset.lidar_ranges[i]
        keep = valid_mask(ranges, s.min_range, s.max_range)
        pts = points_in_vehicle(ranges[keep], angles[keep], ext)[:, :2]
        if k > 0:  # prediction: the odometry increment in each particle's frame, plus noise
            d = poses_odo[k] - poses_odo[k - 1]
            c0, s0 = np.cos(poses_odo[k - 1, 2]), np.sin(poses_odo[k - 1, 2])
            fwd, side = c0 * d[0] + s0 * d[1], -s0 * d[0] + c0 * d[1]
            c, sn = np.cos(particles[:, 2]), np.sin(particles[:, 2])
            dist = np.hypot(d[0], d[1])
            particles[:, 0] += c * fwd - sn * side + rng.normal(0, 0.1 * dist + 1e-3, s.particles)
            particles[:, 1] += sn * fwd + c * side + rng.normal(0, 0.1 * dist + 1e-3, s.particles)
            particles[:, 2] += d[2] + rng.normal(0, 0.1 * abs(d[2]) + 1e-4, s.particles)
        corr = correlate(log_odds, particles, pts, offsets, cells)  # (P, 81)
        best = corr.argmax(axis=1)
        particles[:, 0] += np.tile(offsets, offsets.size)[best]
        particles[:, 1] += np.repeat(offsets, offsets.size)[best]
        score = corr[np.arange(s.particles), best].astype(np.float64)
        logw = np.log(np.maximum(weights, 1e-300)) + (score - score.max()) / s.temperature
        weights = np.exp(logw - logw.max())
        weights /= weights.sum()
        map_scan(log_odds, particles[int(weights.argmax())], pts, cells, s)
        np.clip(log_odds, -s.clamp, s.clamp, out=log_odds)
        if 1.0 / np.sum(weights**2) < 0.2 * s.particles:  # stratified resampling
            u = (np.arange(s.particles) + rng.uniform(0, 1, s.particles)) / s.particles
            index = np.minimum(np.searchsorted(np.cumsum(weights), u), s.particles - 1)
            particles = particles[index]
            weights = np.full(s.particles, 1.0 / s.particles)
    seconds_run = time.perf_counter() - began
    return {
        "style": s.style,
        "scans": int(scans.size),
        "particles": s.particles,
        "seconds": seconds_run,
        "particle_scans_per_second": scans.size * s.particles / seconds_run,
        "final_pose": particles[int(weights.argmax())].tolist(),
    }


def run_anchors(dataset: Dataset, seconds: float, styles: tuple[str, ...] = STYLES) -> dict:
    """Both ways of writing the paper's method, one after the other: {style: result}."""
    return {
        st: run_paper_method(dataset, seconds, replace(PaperSettings(), style=st)) for st in styles
    }


def anchor_line(refs: dict[str, dict[str, Any]]) -> str:
    return ", ".join(
        f"{st} {r['particle_scans_per_second']:.0f} particle-scans/s ({r['scans']} scans in "
        f"{r['seconds']:.1f} s)"
        for st, r in refs.items()
    )


def ratios(particle_scans_per_second: float, refs: dict[str, dict[str, Any]]) -> str:
    """``NNx loops / NNx vectorized``: a rate against each written form of the paper."""
    return " / ".join(
        f"{particle_scans_per_second / r['particle_scans_per_second']:.0f}x {st}"
        for st, r in refs.items()
    )


def _world(pose: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c, sn = np.cos(pose[..., 2, None]), np.sin(pose[..., 2, None])
    return (
        pose[..., 0, None] + c * pts[:, 0] - sn * pts[:, 1],
        pose[..., 1, None] + sn * pts[:, 0] + c * pts[:, 1],
    )


def correlate_vectorized(
    log_odds: np.ndarray, particles: np.ndarray, pts: np.ndarray, offsets: np.ndarray, cells: Cells
) -> np.ndarray:
    """Every particle x offset x point in one expression: (P, O) counts of occupied hits."""
    ox, oy = (a.ravel() for a in np.meshgrid(offsets, offsets))
    wx, wy = _world(particles, pts)  # (P, B)
    gx = cells(wx[:, None, :] + ox[None, :, None])
    gy = cells(wy[:, None, :] + oy[None, :, None])
    return (log_odds[gx, gy] > 0).sum(axis=2)


def correlate_loops(
    log_odds: np.ndarray, particles: np.ndarray, pts: np.ndarray, offsets: np.ndarray, cells: Cells
) -> np.ndarray:
    """The paper's way: per particle, a double loop over the offsets (``mapCorrelation``)."""
    n = offsets.size
    out = np.zeros((len(particles), n * n), np.int64)
    for p, pose in enumerate(particles):
        wx, wy = _world(pose, pts)
        for jy in range(n):
            iy = cells(wy + offsets[jy])
            for jx in range(n):
                ix = cells(wx + offsets[jx])
                out[p, jy * n + jx] = np.sum(log_odds[ix, iy] > 0)
    return out


def map_scan_half_cells(
    log_odds: np.ndarray, pose: np.ndarray, pts: np.ndarray, cells: Cells, s: PaperSettings
) -> None:
    """Log-odds update along each beam: free cells sampled at half-cell steps, hit at the end."""
    end = np.column_stack(_world(pose, pts))
    length = np.hypot(*(end - pose[:2]).T)
    steps = int(np.ceil(length.max() / (0.5 * s.resolution))) if length.size else 0
    if steps == 0:
        return
    f = np.linspace(0.0, 1.0, steps, endpoint=False)
    ray = pose[:2] + f[None, :, None] * (end - pose[:2])[:, None, :]
    free = cells(ray.reshape(-1, 2))
    log_odds[free[:, 0], free[:, 1]] -= s.log_odds
    hit = cells(end)
    log_odds[hit[:, 0], hit[:, 1]] += 2 * s.log_odds  # the free pass touched it once


def map_scan_bresenham(
    log_odds: np.ndarray, pose: np.ndarray, pts: np.ndarray, cells: Cells, s: PaperSettings
) -> None:
    """The paper's way: one Bresenham ray per beam, free up to its end, occupied at it."""
    start = cells(pose[None, :2])[0]
    end = cells(np.column_stack(_world(pose, pts)))
    for ex, ey in end:
        ray = bresenham(int(start[0]), int(start[1]), int(ex), int(ey))
        log_odds[ray[0, :-1], ray[1, :-1]] -= s.log_odds
        log_odds[ray[0, -1], ray[1, -1]] += s.log_odds


def bresenham(x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
    """The cells of the 2D Bresenham line from (x0, y0) to (x1, y1), both ends included: (2, n)."""
    dx, dy = abs(x1 - x0), abs(y1 - y0)
    steep = dy > dx
    major, minor = (dy, dx) if steep else (dx, dy)
    i = np.arange(major + 1)
    # The minor coordinate steps where the accumulated error passes half a cell.
    j = (i * minor + major // 2) // major if major else i
    a, b = (y0, x0) if steep else (x0, y0)
    sa = 1 if (y1 if steep else x1) >= a else -1
    sb = 1 if (x1 if steep else y1) >= b else -1
    u, v = a + sa * i, b + sb * j
    return np.vstack((v, u) if steep else (u, v))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("drive", type=Path)
    parser.add_argument("--seconds", type=float, default=120.0)
    parser.add_argument("--style", choices=STYLES + ("both",), default="both")
    args = parser.parse_args()
    styles = STYLES if args.style == "both" else (args.style,)
    refs = run_anchors(open_dataset(args.drive), args.seconds, styles)
    print(f"paper method (plain numpy, 50 particles, 1 m, every 5th scan): {anchor_line(refs)}")


if __name__ == "__main__":
    main()
