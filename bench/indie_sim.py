"""An independent drive simulator that writes the dataset layout of ../shared/DATASET.md.

Why it exists: the project's accuracy figures come from its own generator, so they may be
tuned to it. This simulator was written without reading that generator, the SLAM engine or
the project's benchmarks; it shares only the file layout (DATASET.md) and the real
parameter files of the KAIST car, which it copies unchanged as the nominal calibration.

What it models:
- Worlds of vertical prisms (walls with a height range) and vertical cylinders (trunks,
  canopies, poles), built from a seed: ``blocks`` (a grid city of ~110 m blocks lined with
  long uniform facades and repetitive parked cars) and ``campus`` (rotated rectangles and
  L-shapes, tree clusters, open lawns, a curved ring road with curved connectors).
- A route over the world's road network that revisits intersections in both directions,
  corners rounded to near-circular arcs (radius 8-15 m) and the heading smoothed so the
  curvature ramps in (clothoid-like), driven in the right lane. Speed up to ``--speed``
  with a lateral acceleration limit, bounded acceleration / braking and a few stops of
  2-5 s. The car is already moving at the start. Motion is integrated on a 5 cm arc-length
  grid and tabulated at 1 kHz; every sensor is sampled from that table.
- Encoders: cumulative ticks of each wheel's true travel (body path +- half the wheel
  base times the heading change), with true diameters = nominal x (1 + error), floored.
- FOG: true yaw increments + constant bias x dt + angle random walk noise (fibre-optic
  grade); roll and pitch increments are white noise only (flat ground).
- Lidar: each beam is a 3-D ray from the mounted sensor (vehicle pose + Vehicle2Lidar R, T)
  that hits the nearest wall or cylinder side within its height range (cylinders also by
  their bottom cap, boxes by their far face), else the ground if it points down, else no
  return (0.0) beyond the maximum range. Gaussian range noise and random dropouts.
  Scans are instantaneous (no motion distortion within a scan).

Ray casting is vectorised: per chunk of scans only the objects near the chunk are kept, and
each object is tested only against the beams inside its azimuth interval as seen from the
lidar (the beams' horizontal azimuths are sorted once), so the work grows with the number of
beam-object crossings, not with beams x objects.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# the real car's parameter files: ../shared beside the repository (or $SLAM_SHARED)
SHARED = Path(os.environ.get("SLAM_SHARED", Path(__file__).resolve().parents[2] / "shared"))
PARAM_DIR = SHARED / "data" / "kaist" / "param"
T0_NS = 1_600_000_000_000_000_000  # first encoder stamp (a UNIX time in ns)
DS = 0.05  # arc-length step of the route (m)
LANE_OFFSET = 1.8  # drive this far right of the road centre line (m)
A_LAT = 1.8  # lateral acceleration limit (m/s^2)
A_ACC = 1.0  # acceleration limit (m/s^2)
A_DEC = 1.6  # braking limit (m/s^2)
ENCODER_HZ = 100.0
FOG_HZ = 1000.0
FOG_ARW_DEG_SQRT_H = 0.07  # angle random walk of the gyro
RANGE_SIGMA = 0.025  # lidar range noise (m)
DROPOUT = 0.03  # share of beams randomly lost


# ----------------------------------------------------------------------------- parameters


def _param_values(text: str) -> dict[str, str]:
    """``Key: value`` lines of a parameter file (comments start with ``*``)."""
    out: dict[str, str] = {}
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("*") or ":" not in line:
            continue
        key, _, value = line.partition(":")
        out[key.strip()] = value.strip()
    return out


def _first_number(value: str) -> float:
    return float(value.split()[0])


@dataclass(frozen=True)
class Nominal:
    """The nominal calibration read from the real parameter files."""

    resolution: int
    diameter_left: float
    diameter_right: float
    wheel_base: float
    beam_angles: np.ndarray  # (B,) rad, in the lidar frame
    max_range: float
    lidar_r: np.ndarray  # (3, 3) vehicle <- lidar
    lidar_t: np.ndarray  # (3,)


def read_nominal(param_dir: Path) -> Nominal:
    enc = _param_values((param_dir / "EncoderParameter.txt").read_text())
    lid = _param_values((param_dir / "lidar_param.txt").read_text())
    ext = _param_values((param_dir / "Vehicle2Lidar.txt").read_text())
    start = _first_number(lid["Start angle"])
    end = _first_number(lid["End angle"])
    step = _first_number(lid["Angular resolution"])
    n_beams = int(round((end - start) / step)) + 1
    return Nominal(
        resolution=int(_first_number(enc["Encoder resolution"])),
        diameter_left=_first_number(enc["Encoder left wheel diameter"]),
        diameter_right=_first_number(enc["Encoder right wheel diameter"]),
        wheel_base=_first_number(enc["Encoder wheel base"]),
        beam_angles=np.radians(np.linspace(start, end, n_beams)),
        max_range=_first_number(lid["Max range"]),
        lidar_r=np.array([float(v) for v in ext["R"].split()]).reshape(3, 3),
        lidar_t=np.array([float(v) for v in ext["T"].split()]),
    )


# ----------------------------------------------------------------------------- worlds


@dataclass
class World:
    """Vertical walls (segments) and vertical cylinders, each with a height range (m)."""

    segs: list[np.ndarray] = field(default_factory=list)  # (4,) px py qx qy
    seg_z: list[tuple[float, float]] = field(default_factory=list)
    circ: list[np.ndarray] = field(default_factory=list)  # (3,) cx cy r
    circ_z: list[tuple[float, float]] = field(default_factory=list)

    def add_polygon(self, pts: np.ndarray, z0: float, z1: float) -> None:
        for a, b in zip(pts, np.roll(pts, -1, axis=0), strict=True):
            self.segs.append(np.array([a[0], a[1], b[0], b[1]]))
            self.seg_z.append((z0, z1))

    def add_box(self, cx: float, cy: float, ang: float, lx: float, ly: float, z1: float) -> None:
        c, s = math.cos(ang), math.sin(ang)
        half = np.array([[-lx, -ly], [lx, -ly], [lx, ly], [-lx, ly]]) / 2.0
        pts = half @ np.array([[c, s], [-s, c]]) + np.array([cx, cy])
        self.add_polygon(pts, 0.0, z1)

    def add_cylinder(self, cx: float, cy: float, r: float, z0: float, z1: float) -> None:
        self.circ.append(np.array([cx, cy, r]))
        self.circ_z.append((z0, z1))

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        segs = np.array(self.segs).reshape(-1, 4)
        circ = np.array(self.circ).reshape(-1, 3)
        return segs, np.array(self.seg_z).reshape(-1, 2), circ, np.array(self.circ_z).reshape(-1, 2)


@dataclass
class Network:
    """Road edges as dense centre-line polylines between node ids."""

    nodes: np.ndarray  # (N, 2)
    edges: dict[tuple[int, int], np.ndarray]  # (a, b) -> (M, 2) from node a to node b


def _line(a: np.ndarray, b: np.ndarray, step: float = 1.0) -> np.ndarray:
    n = max(2, int(np.ceil(np.linalg.norm(b - a) / step)) + 1)
    return a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)


def build_blocks(rng: np.random.Generator) -> tuple[World, Network, dict[str, float]]:
    """A grid city: (n+1) x (n+1) street lines, n x n blocks lined with long facades."""
    n = int(rng.integers(5, 8))
    widths = rng.uniform(15.0, 20.0, n + 1)  # kerb to kerb, per street line
    sizes = rng.uniform(104.0, 116.0, n)  # block sizes between kerbs
    lines = np.concatenate([[0.0], np.cumsum(sizes + (widths[:-1] + widths[1:]) / 2.0)])
    widths_y = rng.uniform(15.0, 20.0, n + 1)
    sizes_y = rng.uniform(104.0, 116.0, n)
    lines_y = np.concatenate([[0.0], np.cumsum(sizes_y + (widths_y[:-1] + widths_y[1:]) / 2.0)])
    world = World()
    for i in range(n):
        for j in range(n):
            x0, x1 = lines[i] + widths[i] / 2, lines[i + 1] - widths[i + 1] / 2
            y0, y1 = lines_y[j] + widths_y[j] / 2, lines_y[j + 1] - widths_y[j + 1] / 2
            _fill_block(world, rng, x0, x1, y0, y1)
    nodes = np.array([[x, y] for x in lines for y in lines_y])
    edges: dict[tuple[int, int], np.ndarray] = {}
    m = n + 1
    for i in range(m):
        for j in range(m):
            a = i * m + j
            for b in ((i + 1) * m + j if i + 1 < m else -1, i * m + j + 1 if j + 1 < m else -1):
                if b >= 0:
                    edges[(a, b)] = _line(nodes[a], nodes[b])
                    edges[(b, a)] = edges[(a, b)][::-1]
    return world, Network(nodes, edges), {"grid_n": n, "lines_per_side": m}


def _fill_block(
    world: World, rng: np.random.Generator, x0: float, x1: float, y0: float, y1: float
) -> None:
    """Facades along the four sides of one block, a few poles, runs of parked cars."""
    walk = rng.uniform(3.0, 5.0)  # sidewalk between the kerb and the facades
    base_h = rng.uniform(8.0, 26.0)
    bx0, bx1, by0, by1 = x0 + walk, x1 - walk, y0 + walk, y1 - walk
    # (start, direction, length, inward normal) of each side, walking along the facade line
    sides = [
        (np.array([bx0, by0]), np.array([1.0, 0.0]), bx1 - bx0, np.array([0.0, 1.0])),
        (np.array([bx1, by1]), np.array([-1.0, 0.0]), bx1 - bx0, np.array([0.0, -1.0])),
        (np.array([bx0, by1]), np.array([0.0, -1.0]), by1 - by0, np.array([1.0, 0.0])),
        (np.array([bx1, by0]), np.array([0.0, 1.0]), by1 - by0, np.array([-1.0, 0.0])),
    ]
    for start, along, length, inward in sides:
        pos = 0.0
        while pos < length - 5.0:
            run = min(rng.uniform(25.0, 60.0), length - pos)
            depth = rng.uniform(15.0, 28.0)
            height = float(np.clip(base_h + rng.normal(0.0, 3.0), 6.0, 30.0))
            a = start + along * pos
            b = start + along * (pos + run)
            world.add_polygon(np.array([a, b, b + inward * depth, a + inward * depth]), 0.0, height)
            pos += run
            if rng.random() < 0.1:  # an occasional gap between buildings
                pos += rng.uniform(4.0, 10.0)
        # kerb line of this side: the facade line moved out by the sidewalk
        kerb = start - inward * walk
        if rng.random() < 0.5:  # a pole at the kerb
            p = kerb + along * rng.uniform(20.0, length - 20.0) + inward * 0.5
            world.add_cylinder(p[0], p[1], 0.15, 0.0, 7.0)
        if rng.random() < 0.6:  # a run of parked cars, all alike, at regular spacing
            count = int(rng.integers(5, 13))
            first = rng.uniform(20.0, max(21.0, length - 20.0 - count * 6.5))
            ang = math.atan2(along[1], along[0])
            for k in range(count):
                if rng.random() < 0.15:
                    continue
                c = kerb + along * (first + 6.5 * k) - inward * 1.1
                if first + 6.5 * k > length - 15.0:
                    break
                van = rng.random() < 0.2
                world.add_box(c[0], c[1], ang, 5.2 if van else 4.5, 1.9, 2.3 if van else 1.5)


def _bezier(a: np.ndarray, c: np.ndarray, b: np.ndarray, step: float = 1.0) -> np.ndarray:
    n = max(3, int(np.linalg.norm(b - a) / step) + 1)
    u = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - u) ** 2 * a + 2 * u * (1 - u) * c + u**2 * b


def build_campus(rng: np.random.Generator) -> tuple[World, Network, dict[str, float]]:
    """A wobbly ring road, four curved connectors to an off-centre crossing, scattered
    rotated buildings, tree clusters and rows, open lawns."""
    r0 = rng.uniform(200.0, 240.0)
    p2, p3 = rng.uniform(0, 2 * np.pi, 2)
    phi = np.linspace(0.0, 2 * np.pi, 4000, endpoint=False)
    rad = r0 * (1.0 + 0.12 * np.sin(2 * phi + p2) + 0.07 * np.sin(3 * phi + p3))
    ring = np.stack([rad * np.cos(phi), rad * np.sin(phi)], axis=1)
    base = rng.uniform(0, np.pi / 2)
    j_idx = [
        int(
            ((base + k * np.pi / 2 + rng.uniform(-0.2, 0.2)) % (2 * np.pi)) / (2 * np.pi) * len(phi)
        )
        for k in range(4)
    ]
    j_idx.sort()
    centre = rng.uniform(-40.0, 40.0, 2)
    nodes = np.vstack([ring[j_idx], centre])
    edges: dict[tuple[int, int], np.ndarray] = {}
    for k in range(4):
        a, b = j_idx[k], j_idx[(k + 1) % 4]
        arc = ring[a : b + 1] if b > a else np.vstack([ring[a:], ring[: b + 1]])
        edges[(k, (k + 1) % 4)] = arc
        edges[((k + 1) % 4, k)] = arc[::-1]
        mid = (nodes[k] + centre) / 2
        d = centre - nodes[k]
        normal = np.array([-d[1], d[0]]) / np.linalg.norm(d)
        conn = _bezier(nodes[k], mid + normal * rng.uniform(-35.0, 35.0), centre)
        edges[(k, 4)] = conn
        edges[(4, k)] = conn[::-1]
    road = np.vstack(list(edges.values()))[::2]
    world = World()
    lo, hi = ring.min(axis=0) - 120.0, ring.max(axis=0) + 120.0
    lawns = [(rng.uniform(lo, hi), rng.uniform(50.0, 90.0)) for _ in range(3)]

    def clear(pts: np.ndarray, margin: float) -> bool:
        dist = np.min(np.linalg.norm(pts[:, None, :] - road[None, :, :], axis=2))
        in_lawn = any(np.any(np.linalg.norm(pts - c, axis=1) < r) for c, r in lawns)
        return bool(dist > margin and not in_lawn)

    placed = 0
    for _ in range(1500):
        if placed >= 170:
            break
        if rng.random() < 0.7:  # most buildings front a road, 18-60 m from its centre line
            c = road[int(rng.integers(len(road)))] + rng.normal(0.0, 1.0, 2) * 40.0
        else:
            c = rng.uniform(lo, hi)
        ang = rng.uniform(0, np.pi)
        lx, ly = rng.uniform(15.0, 70.0), rng.uniform(12.0, 35.0)
        h = rng.uniform(5.0, 25.0)
        rot = np.array([[math.cos(ang), math.sin(ang)], [-math.sin(ang), math.cos(ang)]])
        parts = [(np.zeros(2), lx, ly)]
        if rng.random() < 0.35:  # an L-shape: a second wing at one end
            wy = rng.uniform(15.0, 35.0)
            parts.append((np.array([(lx - ly) / 2, (ly + wy) / 2 - 1.0]), ly, wy))
        outline = []
        for off, ax, ay in parts:
            corners = off + np.array([[-ax, -ay], [ax, -ay], [ax, ay], [-ax, ay]]) / 2.0
            outline.append(corners @ rot + c)
        samples = np.vstack(
            [_line(p, q, 3.0) for o in outline for p, q in zip(o, np.roll(o, -1, 0), strict=True)]
        )
        if not clear(samples, 12.0):
            continue
        for o in outline:
            world.add_polygon(o, 0.0, h)
        placed += 1
    trees = []
    for _ in range(40):  # clusters, half of them by a road
        c = rng.uniform(lo, hi) if rng.random() < 0.5 else road[int(rng.integers(len(road)))]
        trees += list(c + rng.normal(0.0, 14.0, (int(rng.integers(4, 18)), 2)))
    for key in [(0, 4), (2, 4), (1, 2), (3, 0)]:  # rows of trees along some roads
        pts = edges[key]
        for k in range(5, len(pts) - 5, 10):
            t = pts[k + 1] - pts[k - 1]
            nrm = np.array([-t[1], t[0]]) / np.linalg.norm(t)
            trees.append(pts[k] + nrm * 7.0)
            trees.append(pts[k] - nrm * 7.0)
    n_trees = 0
    for p in trees:
        if not clear(p[None, :], 6.0):
            continue
        top = rng.uniform(6.0, 12.0)
        crown = rng.uniform(2.5, 3.5)
        world.add_cylinder(p[0], p[1], rng.uniform(0.15, 0.35), 0.0, crown)
        world.add_cylinder(p[0], p[1], rng.uniform(1.5, 3.0), crown, top)
        n_trees += 1
    for key in [(0, 1), (2, 3)]:  # a few lamp posts along the ring
        pts = edges[key]
        for k in range(20, len(pts) - 20, 60):
            t = pts[k + 1] - pts[k - 1]
            nrm = np.array([-t[1], t[0]]) / np.linalg.norm(t)
            world.add_cylinder(*(pts[k] + nrm * 6.5), 0.12, 0.0, 8.0)
    return world, Network(nodes, edges), {"buildings": placed, "trees": n_trees}


# ----------------------------------------------------------------------------- routes


def blocks_route(
    net: Network, meta: dict[str, float], rng: np.random.Generator, length: float
) -> list[int]:
    """Node sequence: rectangular loops of 1-2 x 1-3 blocks from a shared corner, either sense,
    with short transfers between them; never a U-turn."""
    m = int(meta["lines_per_side"])
    lo, hi = 1, m - 2  # stay on the interior streets (facades on both sides)
    dirs = [(1, 0), (0, 1), (-1, 0), (0, -1)]
    cur = (int(rng.integers(lo, hi + 1)), int(rng.integers(lo, hi + 1)))
    heading = dirs[int(rng.integers(4))]
    seq = [cur]

    def inside(p: tuple[int, int]) -> bool:
        return lo <= p[0] <= hi and lo <= p[1] <= hi

    total = 0.0
    block = 130.0
    while total < length:
        for _ in range(100):
            d1 = dirs[int(rng.integers(4))]
            if d1 == (-heading[0], -heading[1]):
                continue
            d2 = (-d1[1], d1[0]) if rng.random() < 0.5 else (d1[1], -d1[0])
            a, b = int(rng.integers(1, 3)), int(rng.integers(1, 4))
            moves = [d1] * a + [d2] * b + [(-d1[0], -d1[1])] * a + [(-d2[0], -d2[1])] * b
            p, ok = cur, True
            path = []
            for mv in moves:
                p = (p[0] + mv[0], p[1] + mv[1])
                ok = ok and inside(p)
                path.append(p)
            if ok:
                break
        else:
            raise RuntimeError("no loop fits the grid")
        seq += path
        total += len(path) * block
        heading = moves[-1]
        if rng.random() < 0.5:  # a transfer to another corner
            for _ in range(int(rng.integers(1, 3))):
                options = [
                    d
                    for d in dirs
                    if d != (-heading[0], -heading[1]) and inside((cur[0] + d[0], cur[1] + d[1]))
                ]
                heading = options[int(rng.integers(len(options)))]
                cur = (cur[0] + heading[0], cur[1] + heading[1])
                seq.append(cur)
                total += block
    return [i * m + j for i, j in seq]


def _turn(u1: np.ndarray, u2: np.ndarray) -> float:
    return math.atan2(u1[0] * u2[1] - u1[1] * u2[0], float(u1 @ u2))


def _end_dir(poly: np.ndarray, at_end: bool, span: float = 3.0) -> np.ndarray:
    seg = poly[::-1] if at_end else poly
    d = np.cumsum(np.r_[0.0, np.linalg.norm(np.diff(seg, axis=0), axis=1)])
    k = min(int(np.searchsorted(d, span)), len(seg) - 1)
    v = (seg[0] - seg[k]) if at_end else (seg[k] - seg[0])
    return v / np.linalg.norm(v)


def campus_route(net: Network, rng: np.random.Generator, length: float) -> list[int]:
    """A random walk on the ring-and-connector graph: no U-turns, no turn sharper than
    140 deg."""
    a = int(rng.integers(4))
    b = int(rng.choice([(a + 1) % 4, (a + 3) % 4, 4]))
    seq = [a, b]
    total = float(np.sum(np.linalg.norm(np.diff(net.edges[(a, b)], axis=0), axis=1)))
    while total < length:
        prev, cur = seq[-2], seq[-1]
        u1 = _end_dir(net.edges[(prev, cur)], True)
        options = []
        for (x, y), poly in net.edges.items():
            if x == cur and y != prev and abs(_turn(u1, _end_dir(poly, False))) < np.radians(140):
                options.append(y)
        nxt = int(options[int(rng.integers(len(options)))])
        seq.append(nxt)
        total += float(np.sum(np.linalg.norm(np.diff(net.edges[(cur, nxt)], axis=0), axis=1)))
    return seq


def _resample(poly: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every ``step`` metres along a polyline and their arc lengths."""
    d = np.cumsum(np.r_[0.0, np.linalg.norm(np.diff(poly, axis=0), axis=1)])
    keep = np.r_[True, np.diff(d) > 1e-9]
    poly, d = poly[keep], d[keep]
    s = np.arange(0.0, d[-1], step)
    return np.stack([np.interp(s, d, poly[:, 0]), np.interp(s, d, poly[:, 1])], axis=1), s


def _trim(poly: np.ndarray, start: float, end: float) -> np.ndarray:
    d = np.cumsum(np.r_[0.0, np.linalg.norm(np.diff(poly, axis=0), axis=1)])
    s = np.linspace(start, d[-1] - end, max(2, int((d[-1] - end - start) / 0.5) + 1))
    return np.stack([np.interp(s, d, poly[:, 0]), np.interp(s, d, poly[:, 1])], axis=1)


@dataclass
class Path2D:
    """The true path on a uniform arc-length grid: position, heading (unwrapped), curvature."""

    s: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    kappa: np.ndarray
    junction_s: np.ndarray  # arc length of every node passed (corner start for turns)


def join_route(net: Network, seq: list[int], rng: np.random.Generator) -> Path2D:
    """Edges of the node sequence joined by near-circular Hermite fillets at the turns,
    moved to the right lane, heading smoothed over 2 m (curvature ramps) and re-integrated."""
    polys = [net.edges[(a, b)] for a, b in zip(seq[:-1], seq[1:], strict=True)]
    cut = np.zeros(len(polys) + 1)
    fillets: list[tuple[float, float]] = []
    for k in range(len(polys) - 1):
        phi = _turn(_end_dir(polys[k], True), _end_dir(polys[k + 1], False))
        radius = rng.uniform(8.0, 15.0)
        fillets.append((phi, radius))
        cut[k + 1] = radius * math.tan(abs(phi) / 2) if abs(phi) > np.radians(3) else 0.0
    pieces: list[np.ndarray] = []
    junction_len: list[float] = []
    done = 0.0
    for k, poly in enumerate(polys):
        part = _trim(poly, cut[k], cut[k + 1])
        pieces.append(part)
        done += float(np.sum(np.linalg.norm(np.diff(part, axis=0), axis=1)))
        if k == len(polys) - 1:
            break
        junction_len.append(done)
        phi, radius = fillets[k]
        if cut[k + 1] > 0:  # cubic Hermite between the cut points: close to a circular arc
            a, b = part[-1], _trim(polys[k + 1], cut[k + 1], 0.0)[0]
            ta, tb = _end_dir(part, True), _end_dir(polys[k + 1], False)
            mag = 4.0 * radius * math.tan(abs(phi) / 4)
            u = np.linspace(0.0, 1.0, 60)[:, None]
            h00, h10 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u
            h01, h11 = -2 * u**3 + 3 * u**2, u**3 - u**2
            arc = h00 * a + h10 * mag * ta + h01 * b + h11 * mag * tb
            pieces.append(arc[1:-1])
            done += float(np.sum(np.linalg.norm(np.diff(arc, axis=0), axis=1)))
    xy, s = _resample(np.vstack(pieces), DS)
    # move to the right lane, then heading from the lane path, smoothed, re-integrated
    yaw = np.unwrap(np.arctan2(*np.gradient(xy, axis=0).T[::-1]))
    xy = xy + LANE_OFFSET * np.stack([np.sin(yaw), -np.cos(yaw)], axis=1)
    xy, s = _resample(xy, DS)
    yaw = np.unwrap(np.arctan2(*np.gradient(xy, axis=0).T[::-1]))
    win = int(2.0 / DS)
    yaw = np.convolve(np.pad(yaw, win, mode="edge"), np.ones(win) / win, mode="same")[win:-win]
    steps = np.c_[np.cos(yaw), np.sin(yaw)] * DS
    xy = xy[0] + np.vstack([np.zeros(2), np.cumsum(steps[:-1], axis=0)])
    kappa = np.gradient(yaw, DS)
    kwin = int(4.0 / DS)
    kappa = np.convolve(
        np.pad(np.abs(kappa), kwin, mode="edge"), np.ones(kwin) / kwin, mode="same"
    )[kwin:-kwin]
    return Path2D(s=s, xy=xy, yaw=yaw, kappa=kappa, junction_s=np.array(junction_len))


@dataclass
class Motion:
    """The true motion tabulated at 1 kHz (seconds from the first encoder stamp)."""

    t: np.ndarray
    s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    stops: list[tuple[float, float]]  # (arc length, dwell s)


def drive(
    path: Path2D, speed: float, duration: float, rng: np.random.Generator, stops: bool = True
) -> Motion:
    """Speed profile (curvature limit, a few stops unless ``stops`` is False, bounded
    acceleration and braking), time from the arc-length grid, then the motion at 1 kHz."""
    vmax = np.minimum(speed, np.sqrt(A_LAT / np.maximum(path.kappa, 1e-6)))
    # stops at a few junctions within the part of the route the drive will cover
    reach = speed * duration * 0.6
    cand = path.junction_s[(path.junction_s > 200.0) & (path.junction_s < reach)]
    n_stop = min(len(cand), int(rng.integers(3, 6)))
    stop_s = np.sort(rng.choice(cand, n_stop, replace=False)) if n_stop else np.zeros(0)
    dwell = rng.uniform(2.0, 5.0, len(stop_s))
    if not stops:  # the same draws, so the rest of the drive is the same
        stop_s, dwell = stop_s[:0], dwell[:0]
    stop_idx = np.clip(np.round(stop_s / DS).astype(int), 0, len(path.s) - 1)
    vmax[stop_idx] = 0.0
    v = vmax.copy()
    v[0] = min(v[0], 0.6 * speed)  # already moving at the first row
    for i in range(1, len(v)):  # acceleration limit forward
        v[i] = min(v[i], math.sqrt(v[i - 1] ** 2 + 2 * A_ACC * DS))
    for i in range(len(v) - 2, -1, -1):  # braking limit backward
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2 * A_DEC * DS))
    dt = 2 * DS / np.maximum(v[:-1] + v[1:], 1e-6)  # constant acceleration per step
    t_of_s = np.r_[0.0, np.cumsum(dt)]
    # insert each dwell as a repeated arc length at two times
    s_ext, t_ext = path.s.copy(), t_of_s.copy()
    for idx, wait in sorted(zip(stop_idx.tolist(), dwell.tolist(), strict=True), reverse=True):
        t_ext = np.r_[t_ext[: idx + 1], t_ext[idx:] + wait]
        s_ext = np.r_[s_ext[: idx + 1], s_ext[idx:]]
    if t_ext[-1] < duration + 1.0:
        raise RuntimeError(f"route too short: {t_ext[-1]:.0f} s for a {duration:.0f} s drive")
    t = np.arange(-1.0, duration + 1.0, 1.0 / FOG_HZ)
    s = np.interp(t, t_ext, s_ext, left=np.nan)
    s[t < 0] = path.s[0] + v[0] * t[t < 0]  # extrapolate the initial motion backwards
    s = np.maximum(s, 0.0)
    return Motion(
        t=t,
        s=s,
        x=np.interp(s, path.s, path.xy[:, 0]),
        y=np.interp(s, path.s, path.xy[:, 1]),
        yaw=np.interp(s, path.s, path.yaw),
        stops=list(zip(stop_s.tolist(), dwell.tolist(), strict=True)),
    )


# ----------------------------------------------------------------------------- lidar


def beam_directions(nom: Nominal) -> np.ndarray:
    """(B, 3) unit beam directions in the vehicle frame."""
    a = nom.beam_angles
    return np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1) @ nom.lidar_r.T


def _intervals(
    scan: np.ndarray, obj: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Split azimuth intervals that cross +-pi into two."""
    wrap_hi, wrap_lo = hi > np.pi, lo < -np.pi
    s2 = np.r_[scan, scan[wrap_hi], scan[wrap_lo]]
    o2 = np.r_[obj, obj[wrap_hi], obj[wrap_lo]]
    lo2 = np.r_[np.maximum(lo, -np.pi), lo[wrap_hi] * 0 - np.pi, lo[wrap_lo] + 2 * np.pi]
    hi2 = np.r_[np.minimum(hi, np.pi), hi[wrap_hi] - 2 * np.pi, hi[wrap_lo] * 0 + np.pi]
    return s2, o2, lo2, hi2


def _expand(
    lo: np.ndarray, hi: np.ndarray, beam_az_sorted: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(interval id, sorted beam position) of every beam inside every interval."""
    start = np.searchsorted(beam_az_sorted, lo - 1e-9)
    end = np.searchsorted(beam_az_sorted, hi + 1e-9, side="right")
    cnt = np.maximum(end - start, 0)
    rep = np.repeat(np.arange(len(lo)), cnt)
    offs = np.arange(rep.size) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    return rep, start[rep] + offs


def cast_scans(
    world: World,
    ox: np.ndarray,
    oy: np.ndarray,
    yaw: np.ndarray,
    oz: float,
    dirs: np.ndarray,
    max_range: float,
    chunk: int = 40,
) -> np.ndarray:
    """(S, B) ranges (inf: no hit) of beams ``dirs`` (vehicle frame, unit) from lidar origins
    (ox, oy, oz) on vehicles with heading ``yaw``."""
    segs, seg_z, circ, circ_z = world.arrays()
    n_beams = len(dirs)
    beam_az = np.arctan2(dirs[:, 1], dirs[:, 0])
    order = np.argsort(beam_az)
    az_sorted = beam_az[order]
    hnorm = np.hypot(dirs[:, 0], dirs[:, 1])
    ground = np.where(dirs[:, 2] < -1e-9, oz / np.maximum(-dirs[:, 2], 1e-12), np.inf)
    seg_lo = np.minimum(segs[:, :2], segs[:, 2:])
    seg_hi = np.maximum(segs[:, :2], segs[:, 2:])
    out = np.empty((len(ox), n_beams))
    for c0 in range(0, len(ox), chunk):
        sl = slice(c0, min(c0 + chunk, len(ox)))
        cx, cy, cyaw = ox[sl], oy[sl], yaw[sl]
        n_s = len(cx)
        bmin = np.array([cx.min(), cy.min()]) - max_range
        bmax = np.array([cx.max(), cy.max()]) + max_range
        best = np.tile(ground, (n_s, 1)).ravel()
        cos_y, sin_y = np.cos(cyaw), np.sin(cyaw)
        # --- walls
        near = np.nonzero(np.all(seg_hi >= bmin, axis=1) & np.all(seg_lo <= bmax, axis=1))[0]
        if near.size:
            p, q = segs[near, :2], segs[near, 2:]
            rel_p = p[None] - np.stack([cx, cy], axis=1)[:, None]  # (S, K, 2)
            rel_q = q[None] - np.stack([cx, cy], axis=1)[:, None]
            az_p = np.arctan2(rel_p[..., 1], rel_p[..., 0]) - cyaw[:, None]
            az_q = np.arctan2(rel_q[..., 1], rel_q[..., 0]) - cyaw[:, None]
            az_p = (az_p + np.pi) % (2 * np.pi) - np.pi
            dq = (az_q - az_p + np.pi) % (2 * np.pi) - np.pi  # signed angle subtended
            lo = np.minimum(az_p, az_p + dq)
            hi = np.maximum(az_p, az_p + dq)
            e = q - p
            tproj = np.clip(np.einsum("skd,kd->sk", -rel_p, e) / np.sum(e * e, axis=1), 0, 1)
            closest = rel_p + tproj[..., None] * e[None]
            keep = np.hypot(closest[..., 0], closest[..., 1]) < max_range
            si, ki = np.nonzero(keep)
            si, ki, lo, hi = _intervals(si, ki, lo[si, ki], hi[si, ki])
            rep, pos = _expand(lo, hi, az_sorted)
            s_i, k_i, b_i = si[rep], ki[rep], order[pos]
            dx = cos_y[s_i] * dirs[b_i, 0] - sin_y[s_i] * dirs[b_i, 1]
            dy = sin_y[s_i] * dirs[b_i, 0] + cos_y[s_i] * dirs[b_i, 1]
            rp = rel_p[s_i, k_i]
            ex, ey = e[k_i, 0], e[k_i, 1]
            den = dx * ey - dy * ex
            ok = np.abs(den) > 1e-12
            den = np.where(ok, den, 1.0)
            t = (rp[:, 0] * ey - rp[:, 1] * ex) / den
            u = (rp[:, 0] * dy - rp[:, 1] * dx) / den
            z = oz + t * dirs[b_i, 2]
            zz = seg_z[near[k_i]]
            ok &= (t > 0) & (u >= 0) & (u <= 1) & (z >= zz[:, 0]) & (z <= zz[:, 1])
            np.minimum.at(best, s_i[ok] * n_beams + b_i[ok], t[ok])
        # --- cylinders (side, or bottom cap from below)
        cnear = np.nonzero(
            np.all(circ[:, :2] + circ[:, 2:3] >= bmin, axis=1)
            & np.all(circ[:, :2] - circ[:, 2:3] <= bmax, axis=1)
        )[0]
        if cnear.size:
            cc = circ[cnear]
            rel = cc[None, :, :2] - np.stack([cx, cy], axis=1)[:, None]
            dist = np.hypot(rel[..., 0], rel[..., 1])
            keep = (dist > cc[None, :, 2] + 0.05) & (dist - cc[None, :, 2] < max_range)
            si, ki = np.nonzero(keep)
            az = np.arctan2(rel[si, ki, 1], rel[si, ki, 0]) - cyaw[si]
            az = (az + np.pi) % (2 * np.pi) - np.pi
            half = np.arcsin(np.minimum(cc[ki, 2] / dist[si, ki], 1.0))
            si, ki, lo, hi = _intervals(si, ki, az - half, az + half)
            rep, pos = _expand(lo, hi, az_sorted)
            s_i, k_i, b_i = si[rep], ki[rep], order[pos]
            dx = cos_y[s_i] * dirs[b_i, 0] - sin_y[s_i] * dirs[b_i, 1]
            dy = sin_y[s_i] * dirs[b_i, 0] + cos_y[s_i] * dirs[b_i, 1]
            fx, fy = -rel[s_i, k_i, 0], -rel[s_i, k_i, 1]  # origin minus centre
            a2 = hnorm[b_i] ** 2
            b2 = fx * dx + fy * dy
            c2 = fx * fx + fy * fy - cc[k_i, 2] ** 2
            disc = b2 * b2 - a2 * c2
            ok = (disc >= 0) & (a2 > 1e-12)
            t = (-b2 - np.sqrt(np.maximum(disc, 0))) / np.maximum(a2, 1e-12)
            dz = dirs[b_i, 2]
            zz = circ_z[cnear[k_i]]
            z = oz + t * dz
            side = ok & (t > 0) & (z >= zz[:, 0]) & (z <= zz[:, 1])
            # entering through the bottom cap: the ray is below zlo at the side entry
            tc = (zz[:, 0] - oz) / np.where(np.abs(dz) > 1e-12, dz, 1e-12)
            hx, hy = fx + tc * dx, fy + tc * dy
            cap = ok & (z < zz[:, 0]) & (dz > 0) & (tc > 0) & (hx**2 + hy**2 <= cc[k_i, 2] ** 2)
            t = np.where(side, t, tc)
            hit = side | cap
            np.minimum.at(best, s_i[hit] * n_beams + b_i[hit], t[hit])
        out[sl] = best.reshape(n_s, n_beams)
    return out


# ----------------------------------------------------------------------------- writing


def _write_csv(path: Path, t_ns: np.ndarray, values: np.ndarray, fmt: str) -> None:
    """Integer-ns stamp, then the values, comma separated, no header."""
    buf = io.StringIO()
    np.savetxt(buf, values, fmt=fmt, delimiter=",")
    lines = buf.getvalue().splitlines()
    stamps = t_ns.astype(np.int64).astype(str).tolist()
    path.write_text("".join(f"{s},{line}\n" for s, line in zip(stamps, lines, strict=True)))


def _jittered(
    t0: float, rate: float, duration: float, sigma: float, rng: np.random.Generator
) -> np.ndarray:
    t = t0 + np.arange(0.0, duration, 1.0 / rate)
    return t + np.clip(rng.normal(0.0, sigma, t.size), -0.3 / rate, 0.3 / rate)


def simulate(
    out: Path,
    world: str = "blocks",
    duration: float = 300.0,
    lidar_hz: float = 20.0,
    speed: float = 10.0,
    wheel_error_pct: float = 0.3,
    gyro_bias_deg_h: float = 10.0,
    seed: int = 0,
    param_dir: Path = PARAM_DIR,
    stops: bool = True,
) -> dict[str, object]:
    """Write one drive to ``out`` (a dataset folder) and return its ``indie.json`` record."""
    started = time.perf_counter()
    out = Path(out)
    nom = read_nominal(param_dir)
    # independent streams: world and route do not depend on the lidar rate
    streams = np.random.SeedSequence([seed, 1 if world == "campus" else 0]).spawn(5)
    rw, rr, re, rf, rl = (np.random.default_rng(s) for s in streams)
    if world == "blocks":
        wld, net, meta = build_blocks(rw)
        seq = blocks_route(net, meta, rr, speed * duration * 1.3 + 800.0)
    elif world == "campus":
        wld, net, meta = build_campus(rw)
        seq = campus_route(net, rr, speed * duration * 1.3 + 800.0)
    else:
        raise ValueError(f"unknown world {world!r}")
    path = join_route(net, seq, rr)
    mot = drive(path, speed, duration, rr, stops)

    def at(t: np.ndarray, v: np.ndarray) -> np.ndarray:
        return np.interp(t, mot.t, v)

    # encoders: true wheel travel (left / right of the body path), true diameters
    err = re.uniform(0.5, 1.0, 2) * re.choice([-1.0, 1.0], 2) * wheel_error_pct / 100
    d_true = np.array([nom.diameter_left, nom.diameter_right]) * (1.0 + err)
    t_enc = _jittered(0.0, ENCODER_HZ, duration, 1e-4, re)
    s_e, yaw_e = at(t_enc, mot.s), at(t_enc, mot.yaw)
    half_b = nom.wheel_base / 2
    travel = np.stack([s_e - half_b * (yaw_e - yaw_e[0]), s_e + half_b * (yaw_e - yaw_e[0])], 1)
    offset = re.integers(0, 2_000_000, 2)
    ticks = np.floor(travel / (np.pi * d_true) * nom.resolution).astype(np.int64) + offset
    t_enc_ns = T0_NS + np.round(t_enc * 1e9).astype(np.int64)
    # FOG: increments of the true yaw between stamps + bias + angle random walk
    bias = math.radians(gyro_bias_deg_h) / 3600.0
    t_fog = _jittered(-0.005, FOG_HZ, duration + 0.01, 5e-6, rf)
    dt_fog = np.diff(np.r_[t_fog[0] - 1.0 / FOG_HZ, t_fog])
    arw = math.radians(FOG_ARW_DEG_SQRT_H) / 60.0  # rad / sqrt(s)
    d_yaw = np.diff(at(np.r_[t_fog[0] - 1.0 / FOG_HZ, t_fog], mot.yaw))
    d_yaw += bias * dt_fog + rf.normal(0.0, arw, t_fog.size) * np.sqrt(dt_fog)
    d_rp = rf.normal(0.0, arw, (t_fog.size, 2)) * np.sqrt(dt_fog)[:, None]
    fog = np.column_stack([d_rp, d_yaw])
    t_fog_ns = T0_NS + np.round(t_fog * 1e9).astype(np.int64)
    # lidar: instantaneous 3-D scans from the mounted pose
    t_lid = _jittered(
        rl.uniform(0.002, 0.5 / lidar_hz + 0.002), lidar_hz, duration - 0.05, 3e-4, rl
    )
    x_l, y_l, yaw_l = at(t_lid, mot.x), at(t_lid, mot.y), at(t_lid, mot.yaw)
    c, s = np.cos(yaw_l), np.sin(yaw_l)
    lt = nom.lidar_t
    ox, oy = x_l + c * lt[0] - s * lt[1], y_l + s * lt[0] + c * lt[1]
    cast_start = time.perf_counter()
    ranges = cast_scans(wld, ox, oy, yaw_l, float(lt[2]), beam_directions(nom), nom.max_range)
    cast_time = time.perf_counter() - cast_start
    ranges = ranges + rl.normal(0.0, RANGE_SIGMA, ranges.shape)
    ranges[(ranges > nom.max_range) | (rl.random(ranges.shape) < DROPOUT) | (ranges < 0.1)] = 0.0
    t_lid_ns = T0_NS + np.round(t_lid * 1e9).astype(np.int64)
    # ground truth at the encoder stamps, in the frame of the first pose
    x0, y0, yaw0 = at(t_enc[:1], mot.x)[0], at(t_enc[:1], mot.y)[0], yaw_e[0]
    dxw, dyw = at(t_enc, mot.x) - x0, at(t_enc, mot.y) - y0
    gx = math.cos(yaw0) * dxw + math.sin(yaw0) * dyw
    gy = -math.sin(yaw0) * dxw + math.cos(yaw0) * dyw
    gyaw = yaw_e - yaw0
    # write
    (out / "sensor_data").mkdir(parents=True, exist_ok=True)
    shutil.copytree(param_dir, out / "param", dirs_exist_ok=True)
    _write_csv(out / "sensor_data" / "encoder.csv", t_enc_ns, ticks, "%d")
    _write_csv(out / "sensor_data" / "fog.csv", t_fog_ns, fog, "%.6e")
    _write_csv(out / "sensor_data" / "lidar.csv", t_lid_ns, ranges, "%.3f")
    stamps = [f"{t // 1_000_000_000}.{t % 1_000_000_000:09d}" for t in t_enc_ns.tolist()]
    rows = zip(
        stamps,
        gx.tolist(),
        gy.tolist(),
        np.sin(gyaw / 2).tolist(),
        np.cos(gyaw / 2).tolist(),
        strict=True,
    )
    (out / "ground_truth.tum").write_text(
        "".join(f"{t} {x:.6f} {y:.6f} 0.000000 0 0 {qz:.9f} {qw:.9f}\n" for t, x, y, qz, qw in rows)
    )
    returns = ranges > 0
    record: dict[str, object] = {
        "config": {
            "world": world,
            "duration": duration,
            "lidar_hz": lidar_hz,
            "speed": speed,
            "wheel_error_pct": wheel_error_pct,
            "gyro_bias_deg_h": gyro_bias_deg_h,
            "seed": seed,
        },
        "true": {
            "wheel_diameter_left": float(d_true[0]),
            "wheel_diameter_right": float(d_true[1]),
            "wheel_error_left_pct": float(err[0] * 100),
            "wheel_error_right_pct": float(err[1] * 100),
            "wheel_base": nom.wheel_base,
            "gyro_bias_rad_s": bias,
            "fog_arw_deg_sqrt_h": FOG_ARW_DEG_SQRT_H,
            "route_length_m": float(s_e[-1] - s_e[0]),
            "net_yaw_rad": float(gyaw[-1]),
            "start_pose_world": [float(x0), float(y0), float(yaw0)],
            "stops": [[float(a), float(b)] for a, b in mot.stops],
            "range_sigma_m": RANGE_SIGMA,
            "dropout": DROPOUT,
        },
        "world": {
            **meta,
            "walls": len(wld.segs),
            "cylinders": len(wld.circ),
            "route_nodes": len(seq),
        },
        "rows": {"encoder": int(t_enc.size), "fog": int(t_fog.size), "lidar": int(t_lid.size)},
        "lidar_return_share": float(returns.mean()),
        "seconds": {"total": time.perf_counter() - started, "ray_cast": cast_time},
    }
    (out / "indie.json").write_text(json.dumps(record, indent=1))
    return record


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--world", choices=["blocks", "campus"], default="blocks")
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--lidar-hz", type=float, default=20.0)
    ap.add_argument("--speed", type=float, default=10.0)
    ap.add_argument("--wheel-error-pct", type=float, default=0.3)
    ap.add_argument("--gyro-bias-deg-h", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-stops", action="store_true", help="the car never stands still")
    a = ap.parse_args(argv)
    rec = simulate(
        a.out,
        a.world,
        a.duration,
        a.lidar_hz,
        a.speed,
        a.wheel_error_pct,
        a.gyro_bias_deg_h,
        a.seed,
        stops=not a.no_stops,
    )
    print(json.dumps({k: rec[k] for k in ("rows", "lidar_return_share", "seconds")}))
    print(f"route {rec['true']['route_length_m']:.0f} m, written to {a.out}", file=sys.stderr)  # type: ignore[index]
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
