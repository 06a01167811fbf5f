"""What a world offers a 2D lidar along its streets: kerb profiles and their summaries.

A kerb profile samples one side of one street segment (between the two crossing
streets) every ``step_m`` and casts a horizontal ray from the road edge straight out
to the side: the distance to the first box it meets, and that box's kind. From the
profiles: the facade coverage (how much of the street length is lined by a building
close to the road, the grid world's flat walls) and the one-sided stretches (one side
bare to ``reach_m``, the other not, the suburb's open land). Also: when a drive passes
each intersection, and the boxes around a point, to compare two intersections.
World frame, metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from slam_core.synth.world import BUILDING, City


@dataclass(frozen=True)
class KerbProfile:
    """One side of one street segment. ``axis`` 'ew' (street along x) or 'ns'; ``line``
    index of the street, ``segment`` index between crossings, ``side`` -1 (south / west)
    or +1; ``along`` (M,) sample positions along the street (m); ``distance`` (M,) from
    the road edge to the first box outwards (inf: none within reach); ``kind`` (M,) int8
    kind of that box (-1: none)."""

    axis: str
    line: int
    segment: int
    side: float
    along: np.ndarray
    distance: np.ndarray
    kind: np.ndarray


def _ray_hits(
    origins: np.ndarray, direction: np.ndarray, boxes: np.ndarray, reach: float
) -> tuple[np.ndarray, np.ndarray]:
    """Distance (M,) along the 2D ray from each (M, 2) origin in ``direction`` (2,) to the
    first of the (K, 8) boxes, inf beyond ``reach``; and the index of that box (-1)."""
    m = len(origins)
    if len(boxes) == 0:
        return np.full(m, np.inf), np.full(m, -1)
    c, s = boxes[:, 4], boxes[:, 5]
    off = origins[:, None, :] - boxes[None, :, :2]
    o = np.stack([c * off[..., 0] + s * off[..., 1], -s * off[..., 0] + c * off[..., 1]], -1)
    d = np.stack([c * direction[0] + s * direction[1], -s * direction[0] + c * direction[1]], -1)
    half = boxes[None, :, 2:4]
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - o) / d[None]
        t2 = (half - o) / d[None]
    parallel = np.abs(d)[None] < 1e-12
    inside = np.abs(o) <= half
    lo = np.where(parallel, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
    hi = np.where(parallel, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
    t_in, t_out = lo.max(-1), hi.min(-1)
    hit = (t_out >= np.maximum(t_in, 0.0)) & (np.maximum(t_in, 0.0) <= reach)
    dist = np.where(hit, np.maximum(t_in, 0.0), np.inf)
    first = dist.argmin(axis=1)
    best = dist[np.arange(m), first]
    return best, np.where(np.isfinite(best), first, -1)


def kerb_profiles(
    city: City, step_m: float = 1.0, reach_m: float = 40.0, margin_m: float = 2.0
) -> list[KerbProfile]:
    """Profiles of both sides of every street segment, ``margin_m`` clear of the
    crossing roads."""
    out = []
    radius = np.hypot(city.boxes[:, 2], city.boxes[:, 3])
    for axis, lines, widths, cross, cross_w in (
        ("ew", city.street_y, city.width_y, city.street_x, city.width_x),
        ("ns", city.street_x, city.width_x, city.street_y, city.width_y),
    ):
        a_col, c_col = (0, 1) if axis == "ew" else (1, 0)
        for i, (line, width) in enumerate(zip(lines, widths, strict=True)):
            for j in range(len(cross) - 1):
                lo = cross[j] + cross_w[j] / 2 + margin_m
                hi = cross[j + 1] - cross_w[j + 1] / 2 - margin_m
                along = np.arange(lo, hi, step_m)
                for side in (-1.0, 1.0):
                    edge = line + side * width / 2
                    far = edge + side * reach_m
                    near = (
                        (city.boxes[:, a_col] + radius >= lo)
                        & (city.boxes[:, a_col] - radius <= hi)
                        & (city.boxes[:, c_col] + radius >= min(edge, far))
                        & (city.boxes[:, c_col] - radius <= max(edge, far))
                    )
                    idx = np.flatnonzero(near)
                    origins = np.zeros((len(along), 2))
                    origins[:, a_col], origins[:, c_col] = along, edge
                    direction = np.zeros(2)
                    direction[c_col] = side
                    dist, first = _ray_hits(origins, direction, city.boxes[idx], reach_m)
                    kinds = city.kinds[idx]
                    kind = (
                        np.full(len(along), -1)
                        if len(idx) == 0
                        else np.where(first >= 0, kinds[np.maximum(first, 0)], -1)
                    )
                    out.append(KerbProfile(axis, i, j, side, along, dist, kind.astype(np.int8)))
    return out


def facade_coverage(profiles: list[KerbProfile], within_m: float) -> float:
    """Fraction of all kerb samples whose first box is a building within ``within_m``
    of the road edge."""
    hits = sum(int(np.count_nonzero((p.kind == BUILDING) & (p.distance <= within_m)))
               for p in profiles)  # fmt: skip
    return hits / max(sum(len(p.along) for p in profiles), 1)


def one_sided(
    profiles: list[KerbProfile], step_m: float = 1.0, window_m: float = 15.0
) -> dict[str, float]:
    """Street samples where one side is bare (nothing within the profiles' reach) while
    the other side has something within ``window_m`` along the street: their fraction
    of all samples, and the longest such run on one side (m)."""
    by_segment: dict[tuple[str, int, int], dict[float, KerbProfile]] = {}
    for p in profiles:
        by_segment.setdefault((p.axis, p.line, p.segment), {})[p.side] = p
    half = int(round(window_m / step_m))
    total, count, longest = 0, 0, 0
    for sides in by_segment.values():
        seen = {side: np.isfinite(p.distance) for side, p in sides.items()}
        near = {
            side: np.convolve(flag.astype(np.int64), np.ones(2 * half + 1), "same") > 0
            for side, flag in seen.items()
        }
        for side in (-1.0, 1.0):
            flag = ~seen[side] & near[-side]
            total += len(flag)
            count += int(flag.sum())
            run = 0
            for f in flag:
                run = run + 1 if f else 0
                longest = max(longest, run)
    return {"fraction": count / max(total, 1), "longest_m": longest * step_m}


def intersection_passes(
    city: City, t_s: np.ndarray, xy: np.ndarray, radius_m: float = 10.0
) -> list[dict[str, Any]]:
    """Each intersection the (N, 2) positions at (N,) times (s) come within ``radius_m``
    of: its grid indices, centre (m) and the time of closest approach of each pass."""
    out: list[dict[str, Any]] = []
    for i, x in enumerate(city.street_x):
        for j, y in enumerate(city.street_y):
            dist = np.hypot(xy[:, 0] - x, xy[:, 1] - y)
            near = dist <= radius_m
            if not near.any():
                continue
            edges = np.flatnonzero(np.diff(np.concatenate([[0], near.astype(np.int8), [0]])))
            passes = [
                float(t_s[a + int(np.argmin(dist[a:b]))])
                for a, b in zip(edges[::2], edges[1::2], strict=True)
            ]
            out.append({"node": [i, j], "xy_m": [float(x), float(y)], "passes_s": passes})
    return out


def local_boxes(city: City, xy: np.ndarray, radius_m: float) -> np.ndarray:
    """(n, 8) boxes whose centre lies within ``radius_m`` of ``xy`` (2,), centres made
    relative to ``xy``, sorted by centre (to compare the surroundings of two places)."""
    keep = np.hypot(city.boxes[:, 0] - xy[0], city.boxes[:, 1] - xy[1]) <= radius_m
    boxes = city.boxes[keep].copy()
    boxes[:, :2] -= xy
    return boxes[np.lexsort((boxes[:, 1], boxes[:, 0]))]


def layout_mismatch(city: City, a_xy: np.ndarray, b_xy: np.ndarray, radius_m: float) -> float:
    """Largest difference (m) between a box around ``a_xy`` and its nearest counterpart
    around ``b_xy`` (every column of the box table, centres relative to each point), both ways;
    0 when the two places are surrounded by the same boxes within ``radius_m``."""
    a = local_boxes(city, a_xy, radius_m)
    b_wide = local_boxes(city, b_xy, radius_m + 1.0)
    b = local_boxes(city, b_xy, radius_m)
    a_wide = local_boxes(city, a_xy, radius_m + 1.0)
    worst = 0.0
    for near, wide in ((a, b_wide), (b, a_wide)):
        if len(near) and not len(wide):
            return float("inf")
        if len(near):
            diff = np.abs(near[:, None, :] - wide[None, :, :]).max(-1)
            worst = max(worst, float(diff.min(axis=1).max()))
    return worst
