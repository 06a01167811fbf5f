"""SE(2) pose graphs: relative-pose algebra and a sparse robust solver (GTSAM).

A graph is a set of (N, 3) node poses [x, y, yaw] (world frame, m and rad) and ``Edges``:
relative-pose measurements between two nodes with their information. ``solve`` optimises
it with GTSAM's batch Levenberg-Marquardt (``Pose2`` values, ``BetweenFactorPose2``
factors, the first node held by a tight prior); loop edges carry a Dynamic Covariance
Scaling kernel (``noiseModel.Robust`` with ``mEstimator.DCS``, Agarwal et al. 2013), a
closed form of switchable constraints, so a false loop that passed verification is
switched off instead of bending the map.

Why GTSAM: it is the field's reference library for factor graphs, ships Python wheels,
and eliminates the sparse graph with a fill-reducing ordering (COLAMD) and multifrontal
Cholesky: a 10,000-node chain with loops optimises in about a second here, where the
dense normal equations this module replaced needed 0.7 GB for 1500 nodes. Batch LM rather
than iSAM2: the back end runs once after the filter on the whole graph, with a few rounds
of loop detection in between, so incremental updates would buy nothing; batch also gives
the same result whatever order the loops were found in.

Deterministic: GTSAM's elimination is a fixed sequence of dense operations for a given
graph and ordering, so the same graph gives the same bytes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np

from slam_core.errors import GeometryError
from slam_core.se2 import between, wrap

# Edge kinds: the filter's (or scan matching's) step, odometry, a verified loop closure.
SEQUENTIAL, ODOMETRY, LOOP = 0, 1, 2


@dataclass
class Edges:
    """Pose-graph edges: ``z[e]`` (3,) is node ``j[e]``'s pose in node ``i[e]``'s frame,
    ``info[e]`` (3, 3) its information (in ``i``'s frame, [x m, y m, yaw rad]),
    ``kind[e]`` one of ``SEQUENTIAL``, ``ODOMETRY``, ``LOOP`` (loops are robust)."""

    i: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    j: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    z: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    info: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    kind: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int8))

    def __len__(self) -> int:
        return int(self.i.shape[0])

    @property
    def robust(self) -> np.ndarray:
        """(E,) True for the edges with the DCS kernel (loop closures)."""
        return self.kind == LOOP

    def extend(
        self, i: np.ndarray, j: np.ndarray, z: np.ndarray, info: np.ndarray, kind: int
    ) -> None:
        """Append edges: ``i``, ``j`` (E,), ``z`` (E, 3), ``info`` (E, 3, 3) or (3, 3)."""
        i = np.asarray(i, dtype=np.int64).reshape(-1)
        z = np.asarray(z, dtype=np.float64).reshape(-1, 3)
        info = np.broadcast_to(np.asarray(info, dtype=np.float64), (i.shape[0], 3, 3))
        self.i = np.concatenate([self.i, i])
        self.j = np.concatenate([self.j, np.asarray(j, dtype=np.int64).reshape(-1)])
        self.z = np.concatenate([self.z, z])
        self.info = np.concatenate([self.info, info])
        self.kind = np.concatenate([self.kind, np.full(i.shape[0], kind, dtype=np.int8)])

    def add(self, i: int, j: int, z: np.ndarray, info: np.ndarray, kind: int) -> None:
        """Append one edge."""
        self.extend(np.array([i]), np.array([j]), np.asarray(z)[None], info, kind)

    def subset(self, keep: np.ndarray) -> Edges:
        """The edges where the (E,) mask ``keep`` is True, in order."""
        return Edges(self.i[keep], self.j[keep], self.z[keep], self.info[keep], self.kind[keep])

    def joined(self, other: Edges) -> Edges:
        """These edges, then ``other``'s (of any kinds)."""
        cat = np.concatenate
        return Edges(
            cat([self.i, other.i]),
            cat([self.j, other.j]),
            cat([self.z, other.z]),
            cat([self.info, other.info]),
            cat([self.kind, other.kind]),
        )


def information(sigma_xy: float, sigma_yaw: float) -> np.ndarray:
    """(3, 3) diagonal information of independent x, y (m) and yaw (rad) errors."""
    return np.diag([1.0 / sigma_xy**2, 1.0 / sigma_xy**2, 1.0 / sigma_yaw**2])


def informations(var_xy: np.ndarray, var_yaw: np.ndarray) -> np.ndarray:
    """(E, 3, 3) diagonal informations from (E,) variances of x and y (m^2) and yaw (rad^2)."""
    out = np.zeros((np.shape(var_xy)[0], 3, 3))
    out[:, 0, 0] = out[:, 1, 1] = 1.0 / np.asarray(var_xy)
    out[:, 2, 2] = 1.0 / np.asarray(var_yaw)
    return out


def edge_errors(poses: np.ndarray, edges: Edges) -> np.ndarray:
    """(E, 3) residuals ``between(x_i, x_j) - z`` (yaw wrapped)."""
    r = between(poses[edges.i], poses[edges.j]) - edges.z
    r[:, 2] = wrap(r[:, 2])
    return r


def dcs_scales(poses: np.ndarray, edges: Edges, phi: float) -> tuple[np.ndarray, np.ndarray]:
    """(E,) each edge's chi2 at ``poses`` and its DCS scale ``s = min(1, 2 phi / (phi +
    chi2))`` (meaningful for the robust edges)."""
    r = edge_errors(poses, edges)
    chi2 = np.einsum("ea,eab,eb->e", r, edges.info, r)
    return chi2, np.minimum(1.0, 2.0 * phi / (phi + chi2))


def edge_weights(poses: np.ndarray, edges: Edges, phi: float) -> np.ndarray:
    """(E,) kernel weights at ``poses``: 1 for plain edges; DCS ``s^2`` (``dcs_scales``) for
    robust edges (an edge with weight < 0.5 is "switched off")."""
    _, s = dcs_scales(poses, edges, phi)
    return np.where(edges.robust, s * s, 1.0)


# --- solver -----------------------------------------------------------------------------
def _noise(info: np.ndarray) -> gtsam.noiseModel.Base:
    # GTSAM orders Pose2 tangent vectors [x, y, theta] like ours.
    return gtsam.noiseModel.Gaussian.Information(np.ascontiguousarray(info))


class _Factors:
    """The GTSAM factors of ``edges``, made once and reused by every solve of the same
    edges (the DCS parameter changes only the loops' kernels): each plain edge's
    ``BetweenFactorPose2``, each robust edge's Gaussian noise."""

    def __init__(self, edges: Edges) -> None:
        self.edges = edges
        self._robust = edges.robust.tolist()
        self._ends = list(zip(edges.i.tolist(), edges.j.tolist(), strict=True))
        self._z = [gtsam.Pose2(*z) for z in edges.z.tolist()]
        noises = [_noise(edges.info[e]) for e in range(len(edges))]
        self._noise = noises
        self._plain = [
            None if robust else gtsam.BetweenFactorPose2(i, j, z, noise)
            for robust, (i, j), z, noise in zip(
                self._robust, self._ends, self._z, noises, strict=True
            )
        ]

    def graph(self, prior: gtsam.PriorFactorPose2, phi: float) -> gtsam.NonlinearFactorGraph:
        """The graph: ``prior``, then the edges in order, the robust ones under DCS(``phi``)."""
        graph = gtsam.NonlinearFactorGraph()
        graph.add(prior)
        kernel = gtsam.noiseModel.mEstimator.DCS.Create(phi)
        for e, factor in enumerate(self._plain):
            if factor is None:
                i, j = self._ends[e]
                noise = gtsam.noiseModel.Robust.Create(kernel, self._noise[e])
                factor = gtsam.BetweenFactorPose2(i, j, self._z[e], noise)
            graph.add(factor)
        return graph


def solve(
    poses: np.ndarray,
    edges: Edges,
    phi: float = 5.0,
    iterations: int = 100,
    relative_tolerance: float = 1e-7,
    fixed: int = 0,
) -> np.ndarray:
    """(N, 3) poses minimising the edges' (robust) chi2 from the start ``poses`` (N, 3);
    node ``fixed`` is held by a prior of 1 mm / 1e-4 rad. ``phi`` is the DCS parameter of
    the loop edges (larger: more tolerant). GTSAM batch Levenberg-Marquardt."""
    return solve_annealed(poses, edges, (phi,), iterations, relative_tolerance, fixed)


def solve_annealed(
    poses: np.ndarray,
    edges: Edges,
    phis: Sequence[float],
    iterations: int = 100,
    relative_tolerance: float = 1e-7,
    fixed: int = 0,
) -> np.ndarray:
    """``solve`` once per DCS parameter of ``phis`` in turn, each from the last's result
    (the same bits as calling ``solve`` so; the factors are made once)."""
    x0 = np.asarray(poses, dtype=np.float64)
    n = x0.shape[0]
    if x0.ndim != 2 or x0.shape[1] != 3:
        raise GeometryError(f"poses must be (N, 3), got {x0.shape}")
    if len(edges) == 0 or n < 2:
        return x0.copy()
    if edges.i.min() < 0 or max(edges.i.max(), edges.j.max()) >= n:
        raise GeometryError(f"edges refer to nodes outside 0..{n - 1}")
    factors = _Factors(edges)
    for phi in phis:
        x0 = _solved(x0, factors, phi, iterations, relative_tolerance, fixed)
    return x0


def _solved(
    x0: np.ndarray,
    factors: _Factors,
    phi: float,
    iterations: int,
    relative_tolerance: float,
    fixed: int,
) -> np.ndarray:
    """One batch Levenberg-Marquardt solve of ``factors`` from ``x0`` (N, 3)."""
    n = x0.shape[0]
    prior = gtsam.PriorFactorPose2(
        fixed,
        gtsam.Pose2(*x0[fixed]),
        gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-3, 1e-3, 1e-4])),
    )
    graph = factors.graph(prior, phi)
    initial = gtsam.Values()
    for q, pose in enumerate(x0.tolist()):
        initial.insert(q, gtsam.Pose2(*pose))
    lm = gtsam.LevenbergMarquardtParams()
    lm.setMaxIterations(iterations)
    lm.setRelativeErrorTol(relative_tolerance)
    # One LM iteration per call, not optimize(): a call into GTSAM holds the GIL, and a
    # worker's lock heartbeat (a thread) must get to run during a long solve.
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, initial, lm)
    error = optimizer.error()
    for _ in range(iterations):
        optimizer.iterate()
        new_error = optimizer.error()
        if gtsam.checkConvergence(lm, error, new_error):
            break
        error = new_error
    result = optimizer.values()
    out = np.asarray(gtsam.utilities.extractPose2(result), dtype=np.float64).reshape(n, 3)
    # keep each yaw on the branch of its start, so trajectories stay continuous
    out[:, 2] = x0[:, 2] + wrap(out[:, 2] - x0[:, 2])
    return out
