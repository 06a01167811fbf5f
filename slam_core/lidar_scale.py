"""The odometry's distance scale measured by the lidar: scan-to-scan chords between keyframes.

Loops cannot see a wheel-diameter error (a uniformly scaled trajectory closes every loop),
and the filter's path follows the odometry's scale wherever a street has no structure
along it, so a scale fitted to the filter's path keeps most of the wheels' error (grid
world: 0.9987 for a true 0.9947). The lidar's ranges are metric, though: registering the
cloud around keyframe ``m`` onto the cloud around keyframe ``k`` some metres of path
earlier (point-to-line ICP, Censi 2008) measures their true displacement, precisely along
the path wherever surfaces across it are in view (an intersection's facades, a parked
car's end, a house front), and not at all on a featureless street, where the ICP's
information along the path says so. The scale is the robust ratio of those displacements
to the odometry's over the pairs that see along the path.

The clouds around a keyframe are its neighbours' scans placed by the odometry, whose own
scale error smears them and biases the chord towards that scale; so the clouds are rebuilt
with each new estimate and the informative pairs registered again (the bias shrinks by
about half per round).

Poses (K, 3) [x, y, yaw] world, m and rad; points (P, 2) in the vehicle frame, m.
"""

from __future__ import annotations

from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from slam_core import icp, se2
from slam_core.posegraph_match import PlacedScans, path_cloud
from slam_core.posegraph_odometry import calibrated_odometry, travelled


@dataclass(frozen=True)
class LidarScaleParams:
    """Settings of the lidar's scale measurement (m unless named)."""

    chord: float = 6.0  # path between the two keyframes of a pair
    spacing: float = 4.0  # a pair starts every this many metres of path
    half: float = 3.0  # a keyframe's cloud: the scans within this much path of it
    cell: float = 0.05  # one point per cell of this size in a cloud
    min_points: int = 50
    max_points: int = 600  # a denser cloud is thinned evenly to this many
    neighbours: int = 8  # points of a normal's neighbourhood ...
    neighbour_reach: float = 2.0  # ... all within this distance
    max_flatness: float = 0.1  # smaller / larger eigenvalue: the neighbourhood is a line
    reach: tuple[float, ...] = (1.0, 0.5, 0.3)  # correspondence distance ...
    reach_iterations: int = 3  # ... each for this many iterations, the last until done
    iterations: int = 30
    tolerance: float = 1e-4  # m and rad: the last step's size that ends the registration
    cauchy: float = 0.05  # residual scale of the robust weights
    min_matches: int = 30
    # Information along the path (sum of weighted squared normal components, i.e. the
    # number of well-matched points that face along the path) a pair needs to count.
    min_information: float = 3.0
    max_information: float = 100.0  # cap on a pair's weight: no one corner decides
    min_pairs: int = 10  # fewer informative pairs: no measurement
    round_pairs: int = 200  # the pairs registered in full: the most informative
    rounds: int = 2  # clouds rebuilt with the estimate and these registered again
    # Pairs registered on this many threads (the compiled registration releases
    # the GIL); the result does not depend on it.
    threads: int = 2


@dataclass
class LidarScale:
    """What the measurement found: the scale (``None`` with fewer than ``min_pairs``
    informative pairs), the pairs tried and how many of them saw along the path, and each
    round's estimate."""

    scale: float | None
    pairs: int = 0
    informative: int = 0
    rounds: list[float] = field(default_factory=list)

    def as_dict(self) -> dict[str, object]:
        return {
            "lidar_scale": None if self.scale is None else round(self.scale, 6),
            "lidar_scale_pairs": self.pairs,
            "lidar_scale_informative": self.informative,
        }


def line_normals(points: np.ndarray, p: LidarScaleParams) -> tuple[np.ndarray, np.ndarray]:
    """(P, 2) unit normals of ``points`` (P, 2) and (P,) whether each point's neighbourhood
    is a line (its normal means something): ``slam_core.icp.line_normals``."""
    return icp.line_normals(
        points, min(p.neighbours, points.shape[0]), p.neighbour_reach, p.max_flatness
    )


class _Cloud:
    """A cloud (P, 2) and what a registration needs of it as the source (its normals),
    made on first use: a keyframe's cloud serves every pair it is in and, placed by the
    same poses, the screening and the first full round. Threads may share one: two that
    make the normals at once store equal arrays."""

    def __init__(self, points: np.ndarray, p: LidarScaleParams) -> None:
        self.points = points
        self._p = p
        self._normals: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def normals(self) -> tuple[np.ndarray, np.ndarray]:
        """(P, 2) ``line_normals`` of the points and (L,) the indices of those on a line
        (the only ones a registration matches)."""
        if self._normals is None:
            normals, ok = line_normals(self.points, self._p)
            self._normals = normals, np.flatnonzero(ok)
        return self._normals


class _Clouds:
    """The keyframes' clouds (``cloud_around``) as placed in ``scans``, each built on its
    first use and shared by the pairs (and threads) of a round."""

    def __init__(self, scans: PlacedScans, dist: np.ndarray, p: LidarScaleParams) -> None:
        self.scans = scans
        self._dist = dist
        self._p = p
        self._made: dict[int, _Cloud | None] = {}

    def around(self, k: int) -> _Cloud | None:
        """Keyframe ``k``'s cloud; ``None`` below ``min_points``."""
        if k not in self._made:
            cloud = cloud_around(self.scans, self._dist, k, self._p)
            self._made[k] = None if cloud is None else _Cloud(cloud, self._p)
        return self._made[k]

    def keep(self, keyframes: np.ndarray) -> None:
        """Forget the clouds of all other keyframes (``keyframes`` (N,) int)."""
        wanted = set(keyframes.tolist())
        self._made = {k: c for k, c in self._made.items() if k in wanted}


def register(
    src: np.ndarray,
    dst: np.ndarray,
    guess: np.ndarray,
    p: LidarScaleParams,
    along: np.ndarray | None = None,
    screen: bool = False,
) -> tuple[np.ndarray, np.ndarray] | None:
    """The pose (3,) of ``src``'s frame in ``dst``'s by point-to-line ICP from ``guess``,
    and its information (3, 3) (Gauss-Newton, robust weights); ``None`` when fewer than
    ``min_matches`` points find a partner, or, given the unit direction ``along`` (2,),
    when the first iteration's information along it is already below ``min_information``
    (it only falls as the correspondence distance shrinks; most pairs of a featureless
    street end there); with ``screen`` only that first iteration (the guess and its
    information). Normals are the source's: its cloud is the nearer view of the surfaces
    both see, so the denser."""
    return _icp(_Cloud(src, p), _Cloud(dst, p), guess, p, along, screen)


def _icp(
    source: _Cloud,
    target: _Cloud,
    guess: np.ndarray,
    p: LidarScaleParams,
    along: np.ndarray | None,
    screen: bool,
) -> tuple[np.ndarray, np.ndarray] | None:
    """``register`` on the clouds' parts (made once per cloud): ``slam_core.icp.icp``."""
    normals, lines = source.normals
    status, x, h = icp.icp(
        source.points,
        normals,
        lines,
        target.points,
        np.asarray(guess, dtype=np.float64),
        np.asarray(p.reach, dtype=np.float64),
        p.reach_iterations,
        p.iterations,
        p.tolerance,
        p.cauchy,
        p.min_matches,
        np.zeros(0) if along is None else np.asarray(along, dtype=np.float64),
        p.min_information,
        screen,
    )
    return (x, h) if status == icp.DONE else None


def _along_information(h: np.ndarray, along: np.ndarray) -> float:
    """Information (3, 3) ``h`` on the translation along the unit direction ``along`` (2,),
    the heading and the other direction marginalised out."""
    return float(icp.along_information(h, np.asarray(along, dtype=np.float64)))


def chord_pairs(dist: np.ndarray, p: LidarScaleParams) -> np.ndarray:
    """(N, 2) keyframe index pairs (k, m), ``chord`` m of path apart, one every
    ``spacing`` m of path."""
    if dist.size == 0 or dist[-1] <= p.chord:
        return np.zeros((0, 2), dtype=np.int64)
    k = np.unique(np.searchsorted(dist, np.arange(0.0, dist[-1] - p.chord, p.spacing)))
    m = np.searchsorted(dist, dist[k] + p.chord)
    ok = m < dist.size
    return np.column_stack([k[ok], m[ok]]).astype(np.int64)


def robust_ratio(along: np.ndarray, odo: np.ndarray, info: np.ndarray) -> float:
    """The ratio ``along / odo`` over pairs, weighted by ``info`` (capped by the caller),
    as an M-estimate (Cauchy, scale from the median absolute deviation) from the weighted
    median: a pair that matched the wrong corner does not move it."""
    ratio = along / odo
    w0 = info * odo**2  # a pair's information on the ratio
    order = np.argsort(ratio)
    cum = np.cumsum(w0[order])
    est = float(ratio[order][np.searchsorted(cum, cum[-1] / 2.0)])
    mad = float(np.median(np.abs(ratio - est))) * 1.4826
    scale = max(mad, 1e-5)
    for _ in range(10):
        w = w0 / (1.0 + ((ratio - est) / (2.385 * scale)) ** 2)
        est = float(w @ ratio / w.sum())
    return est


def lidar_scale(
    odometry: np.ndarray,
    t_s: np.ndarray,
    bias: float,
    points: Sequence[np.ndarray],
    p: LidarScaleParams,
) -> LidarScale:
    """The odometry's (K, 3) distance scale from the keyframes' scans ``points`` (K lists
    of (P, 2)); ``bias`` (rad/s) is the gyro's, already fitted, ``t_s`` (K,) s the
    keyframes' stamps."""
    base = calibrated_odometry(odometry, t_s, 1.0, bias)
    dist = travelled(base)
    pairs = chord_pairs(dist, p)
    out = LidarScale(None, pairs=int(pairs.shape[0]))
    scale = 1.0
    with ThreadPoolExecutor(max(1, p.threads)) as pool:

        def measured(clouds: _Clouds, screen: bool) -> list[tuple[tuple[int, int], _Chord]]:
            def one(km: tuple[int, int]) -> _Chord | None:
                return _measure(clouds, km[0], km[1], p, screen)

            todo = [(int(k), int(m)) for k, m in pairs]
            chords = pool.map(one, todo)
            return [(km, c) for km, c in zip(todo, chords, strict=True) if c is not None]

        # the pairs that see along the path, by their information at the guess; the most
        # informative registered in full, with the clouds placed by each estimate (the
        # first by the guess: the screened clouds)
        screened = _Clouds(PlacedScans(base, points), dist, p)
        kept = measured(screened, screen=True)
        out.informative = len(kept)
        best = np.argsort(-np.array([c.info for _, c in kept]), kind="stable")[: p.round_pairs]
        pairs = np.array([km for km, _ in kept], dtype=np.int64).reshape(-1, 2)[np.sort(best)]
        screened.keep(pairs.ravel())
        for _ in range(p.rounds + 1):
            clouds = screened
            if scale != 1.0:
                placed = calibrated_odometry(odometry, t_s, scale, bias)
                clouds = _Clouds(PlacedScans(placed, points), dist, p)
            kept = measured(clouds, screen=False)
            if len(kept) < p.min_pairs:
                return LidarScale(None, out.pairs, out.informative, out.rounds)
            along, info = np.array([c.along for _, c in kept]), np.array([c.info for _, c in kept])
            odo = np.array([c.length for _, c in kept]) / scale  # the uncalibrated odometry's
            scale = robust_ratio(along, odo, info)
            out.rounds.append(scale)
    out.scale = scale
    return out


@dataclass(frozen=True)
class _Chord:
    along: float  # the registration's displacement along the odometry's chord (m)
    length: float  # the odometry's chord, as placed (m)
    info: float  # the registration's information along it, capped


def _measure(
    clouds: _Clouds,
    k: int,
    m: int,
    p: LidarScaleParams,
    screen: bool = False,
) -> _Chord | None:
    """Pair (k, m) registered (``screen``: its first iteration only), if it sees along
    the path."""
    z_odo = se2.between(clouds.scans.poses[k], clouds.scans.poses[m])
    length = float(np.hypot(z_odo[0], z_odo[1]))
    if length <= 0.0:
        return None
    u = z_odo[:2] / length
    dst, src = clouds.around(k), clouds.around(m)
    if dst is None or src is None:
        return None
    got = _icp(src, dst, z_odo, p, u, screen)
    if got is None:
        return None
    z, h = got
    info = _along_information(h, u)
    if info < p.min_information:
        return None
    return _Chord(float(u @ z[:2]), length, min(info, p.max_information))


def cloud_around(
    scans: PlacedScans, dist: np.ndarray, k: int, p: LidarScaleParams
) -> np.ndarray | None:
    """The scans within ``half`` m of path of keyframe ``k`` as placed in ``scans``, in
    ``k``'s frame, one point per ``cell``, at most ``max_points``; ``None`` below
    ``min_points``."""
    cloud = path_cloud(scans, dist, k, p.half, p.cell, p.max_points)
    return None if cloud.shape[0] < p.min_points else cloud  # max_points > min_points
