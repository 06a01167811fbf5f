"""The observation model: how well a scan fits the map around each particle.

It holds the search's tables (yaw offsets, the Gaussian prior on offsets), the scratch the
kernels write into (best score and offset per particle, the likelihood field's scores),
and the two correlation models: counting scan points on occupied cells (``occupied``, or
``known`` with the points on known cells only; ``search.correlate``, branch and bound, or
``kernels.correlate``, exhaustive, the same answer: ``RunParams.search``) and the likelihood
field (``field``; ``likelihood.correlate_field``). See ``RunParams.correlation``.
"""

from __future__ import annotations

import numpy as np

from slam_core import kernels, likelihood, search
from slam_core.config import RunParams
from slam_core.grid import TiledGrid


def offset_tables(params: RunParams) -> tuple[np.ndarray, np.ndarray]:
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


class ObservationModel:
    """Scores a scan against the map at offsets around every particle (``params``: the
    search, prior and model; ``n_beams``: beams per scan, the most points a scan has).

    After :meth:`correlate`, ``best_score`` (N,) holds each particle's best score minus the
    priors (correlation units) and ``best_offset`` (N, 3) / ``refined`` (N, 3) its offset.
    """

    def __init__(self, params: RunParams, n_beams: int) -> None:
        self.params = params
        n = params.particles
        self.yaw_offsets, self.prior = offset_tables(params)
        self.yaw_neighbours = likelihood.yaw_neighbours(self.yaw_offsets)
        self.best_score = np.zeros(n)
        self.best_offset = np.zeros((n, 3), dtype=np.int64)
        self.scratch = kernels.correlation_scratch(n, params.offsets_k)
        width = 2 * params.offsets_k + 1
        n_field = n if params.correlation == "field" else 0
        self.field_scores = np.zeros((n_field, len(self.yaw_offsets), width, width))
        self.refined = np.zeros((n, 3))
        n_pen = n if params.heading_sigma_deg is not None else 0
        self.yaw_penalty = np.zeros((n_pen, len(self.yaw_offsets)))
        self.support = np.ones(n_beams, dtype=np.int32)

    def supported(self, ref: np.ndarray, points: np.ndarray, grid: TiledGrid) -> np.ndarray:
        """(P,) int32 mask of the (P, 2) vehicle-frame ``points`` that count: those on known
        cells seen from the (3,) estimate ``ref`` ('known', 'field'), else all."""
        support = self.support[: points.shape[0]]
        if self.params.correlation in ("known", "field"):
            kernels.support_mask(ref, points, *grid.kernel_args(), support)
        else:
            support[:] = 1
        return support

    def penalise_heading(self, err: np.ndarray, sigma_deg: float) -> None:
        """The gyro heading prior of width ``sigma_deg``: (N,) heading errors (rad) of the
        particles before each yaw offset."""
        sig = np.deg2rad(sigma_deg)
        self.yaw_penalty[:] = (err[:, None] + self.yaw_offsets[None, :]) ** 2 / (2.0 * sig**2)

    def correlate(
        self, particles: np.ndarray, points: np.ndarray, support: np.ndarray, grid: TiledGrid
    ) -> None:
        """Best score and offset of every (N, 3) particle for the (P, 2) ``points``."""
        p = self.params
        if p.correlation == "field":
            self._correlate_field(particles, points, support, grid)
        else:
            match = search.correlate if p.search == "multires" else kernels.correlate
            match(
                particles,
                points,
                self.yaw_offsets,
                p.offsets_k,
                *grid.kernel_args(),
                self.prior,
                support,
                self.best_score,
                self.best_offset,
                self.scratch,
                self.yaw_penalty,
            )

    def move_to_best(self, particles: np.ndarray, resolution: float) -> None:
        """Move each (N, 3) particle (in place) by its best offset of :meth:`correlate`."""
        if self.params.correlation == "field":
            particles += self.refined
        else:
            particles[:, :2] += self.best_offset[:, :2] * resolution
            particles[:, 2] += self.yaw_offsets[self.best_offset[:, 2]]

    def _correlate_field(
        self, particles: np.ndarray, points: np.ndarray, support: np.ndarray, grid: TiledGrid
    ) -> None:
        """``likelihood.correlate_field`` on the window of the map this scan can reach."""
        p = self.params
        g = grid
        reach = float(np.sqrt((points**2).sum(axis=1).max())) if points.shape[0] else 0.0
        pad = p.offsets_k + 3  # cells: the offsets plus the bilinear neighbour
        lo = np.floor((particles[:, :2].min(axis=0) - reach) / g.resolution) - pad
        hi = np.ceil((particles[:, :2].max(axis=0) + reach) / g.resolution) + pad
        window = likelihood.field_window(
            (g.shift, g.table, g.ty0, g.tx0, g.pool),
            (int(lo[0]), int(lo[1]), int(hi[0]) + 1, int(hi[1]) + 1),
            g.resolution,
            p.field_sigma,
        )
        likelihood.correlate_field(
            particles,
            points,
            support,
            self.yaw_offsets,
            self.yaw_neighbours,
            p.offsets_k,
            g.resolution,
            window.field,
            window.ix0,
            window.iy0,
            self.prior,
            self.yaw_penalty,
            self.field_scores,
            self.best_score,
            self.best_offset,
            self.refined,
        )
