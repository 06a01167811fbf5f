"""The seed paper's method in plain numpy: the ratio anchor of the speed benchmarks.

Schaller's particle filter SLAM as the paper describes it (PAPER.md): 50 particles, 1 m
cells, every 5th scan; differential-drive prediction from the odometry with noise
proportional to the motion; the correlation of each particle's scan with the map (the
count of scan points on occupied cells) over a 9 x 9 grid of cell offsets, the particle
moved to its best offset; softmax weights; stratified resampling when N_eff < 0.2 N; the
log-odds map updated from the best particle along each beam. Plain numpy throughout, no
compiled kernels: what the project's engine is measured against.

    .venv/bin/python bench/paper_reference.py DRIVE [--seconds 120]

prints particle-scans per second on the first ``--seconds`` of the drive.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slam_core.io.dataset import Dataset, open_dataset
from slam_core.lidar import points_in_vehicle, valid_mask
from slam_core.motion import odometry_of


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


def run_paper_method(dataset: Dataset, seconds: float, s: PaperSettings, seed: int = 0) -> dict:
    """Run the reference on the first ``seconds`` of the drive; returns counts and time."""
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
    ox, oy = (a.ravel() for a in np.meshgrid(offsets, offsets))
    particles = np.tile(poses_odo[0], (s.particles, 1))
    weights = np.full(s.particles, 1.0 / s.particles)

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
        # Correlation over the offsets: (P, O, B) world points.
        c, sn = np.cos(particles[:, 2]), np.sin(particles[:, 2])
        wx = particles[:, 0, None] + c[:, None] * pts[:, 0] - sn[:, None] * pts[:, 1]
        wy = particles[:, 1, None] + sn[:, None] * pts[:, 0] + c[:, None] * pts[:, 1]
        gx = cells(wx[:, None, :] + ox[None, :, None])
        gy = cells(wy[:, None, :] + oy[None, :, None])
        corr = (log_odds[gx, gy] > 0).sum(axis=2)
        best = corr.argmax(axis=1)
        particles[:, 0] += ox[best]
        particles[:, 1] += oy[best]
        score = corr[np.arange(s.particles), best].astype(np.float64)
        logw = np.log(np.maximum(weights, 1e-300)) + (score - score.max()) / s.temperature
        weights = np.exp(logw - logw.max())
        weights /= weights.sum()
        pose = particles[int(weights.argmax())]
        _map_scan(log_odds, pose, pts, cells, s)
        if 1.0 / np.sum(weights**2) < 0.2 * s.particles:  # stratified resampling
            u = (np.arange(s.particles) + rng.uniform(0, 1, s.particles)) / s.particles
            index = np.minimum(np.searchsorted(np.cumsum(weights), u), s.particles - 1)
            particles = particles[index]
            weights = np.full(s.particles, 1.0 / s.particles)
    seconds_run = time.perf_counter() - began
    return {
        "scans": int(scans.size),
        "particles": s.particles,
        "seconds": seconds_run,
        "particle_scans_per_second": scans.size * s.particles / seconds_run,
    }


def _map_scan(log_odds: np.ndarray, pose: np.ndarray, pts: np.ndarray, cells, s) -> None:  # type: ignore[no-untyped-def]
    """Log-odds update along each beam: free cells sampled at half-cell steps, hit at the end."""
    c, sn = np.cos(pose[2]), np.sin(pose[2])
    end = np.column_stack(
        [pose[0] + c * pts[:, 0] - sn * pts[:, 1], pose[1] + sn * pts[:, 0] + c * pts[:, 1]]
    )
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
    np.clip(log_odds, -s.clamp, s.clamp, out=log_odds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("drive", type=Path)
    parser.add_argument("--seconds", type=float, default=120.0)
    args = parser.parse_args()
    r = run_paper_method(open_dataset(args.drive), args.seconds, PaperSettings())
    print(
        f"paper method (plain numpy, 50 particles, 1 m, every 5th scan): {r['scans']} scans in "
        f"{r['seconds']:.1f} s, {r['particle_scans_per_second']:.0f} particle-scans/s"
    )


if __name__ == "__main__":
    main()
