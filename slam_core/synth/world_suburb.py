"""The ``suburb`` world: low sparse houses, trees, open lots, one-sided streets.

Each block side facing a street is cut into lots; a lot holds a low house set well back
from the sidewalk (or stays open) and maybe a tree in its front yard, with a few street
trees, poles and parked cars at the kerb. Along many street segments one whole side is
open land (a park, a field): nothing stands there, so for long stretches the lidar sees
structure on one side of the car only.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from slam_core.errors import ParameterError
from slam_core.synth.blocks import (
    BoxCollector,
    StreetLayout,
    add_clutter,
    build_world,
)
from slam_core.synth.config import SynthConfig
from slam_core.synth.world import City

Interval = tuple[float, float]
# Sides of a block: the street it faces lies south, north, west or east of it.
SOUTH, NORTH, WEST, EAST = "S", "N", "W", "E"


@dataclass(frozen=True)
class SuburbStyle:
    """Sizes of the suburb world (metres; ranges are (low, high) drawn uniformly)."""

    blocks_x: int = 5
    blocks_y: int = 4
    block_m: Interval = (80.0, 130.0)
    street_width_m: Interval = (10.0, 14.0)
    lot_width_m: Interval = (18.0, 30.0)
    open_lot_prob: float = 0.35
    house_width_m: Interval = (8.0, 14.0)
    house_depth_m: Interval = (8.0, 12.0)
    house_setback_m: Interval = (5.0, 10.0)
    house_height_m: Interval = (4.0, 8.0)
    yard_tree_prob: float = 0.5
    street_tree_spacing_m: float = 35.0  # mean, on kerbs that are not open
    one_sided_prob: float = 0.45  # chance a street segment has one whole side open
    parked_cars_per_100m: float = 1.0
    pole_spacing_m: float = 45.0

    def __post_init__(self) -> None:
        for name in ("open_lot_prob", "yard_tree_prob", "one_sided_prob"):
            if not 0 <= getattr(self, name) <= 1:
                raise ParameterError(f"SuburbStyle: {name} must be in [0, 1]")
        if self.blocks_x < 1 or self.blocks_y < 1:
            raise ParameterError("SuburbStyle: need at least one block each way")

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def open_sides(
    rng: np.random.Generator, layout: StreetLayout, prob: float
) -> set[tuple[int, int, str]]:
    """Block sides (i, j, side) left open: for each street segment, with ``prob``, the
    block on one of its two sides (chosen at random) keeps that side empty."""
    out: set[tuple[int, int, str]] = set()
    nx, ny = len(layout.street_x) - 1, len(layout.street_y) - 1
    for j in range(ny + 1):  # east-west street j: blocks (i + 1, j) south, (i + 1, j + 1) north
        for i in range(nx):
            if rng.random() < prob:
                out.add((i + 1, j, NORTH) if rng.random() < 0.5 else (i + 1, j + 1, SOUTH))
    for i in range(nx + 1):  # north-south street i: blocks (i, j + 1) west, (i + 1, j + 1) east
        for j in range(ny):
            if rng.random() < prob:
                out.add((i, j + 1, EAST) if rng.random() < 0.5 else (i + 1, j + 1, WEST))
    return out


def suburb_block(
    rng: np.random.Generator,
    span_x: Interval,
    span_y: Interval,
    open_: set[str],
    style: SuburbStyle,
) -> tuple[list[tuple[float, float, float, float, float]], list[tuple[float, float]]]:
    """Houses [x0, y0, x1, y1, height] and yard trees (x, y) along the block's sides that
    are not in ``open_``. South and north sides run the full width; west and east sides
    only between them, clear of the corner lots."""
    houses: list[tuple[float, float, float, float, float]] = []
    trees: list[tuple[float, float]] = []
    # West and east lots keep clear of the corner lots and of the view across them: a
    # bare south or north side stays bare 30 m deep.
    reach = max(style.house_setback_m[1] + style.house_depth_m[1] + 2.0, 34.0)
    for side in (SOUTH, NORTH, WEST, EAST):
        horizontal = side in (SOUTH, NORTH)
        along = span_x if horizontal else (span_y[0] + reach, span_y[1] - reach)
        if side in open_ or along[1] - along[0] < style.lot_width_m[0]:
            continue
        # Distance inwards from the block edge on this side: front = edge + d * inward.
        edge, inward = {
            SOUTH: (span_y[0], 1.0), NORTH: (span_y[1], -1.0),
            WEST: (span_x[0], 1.0), EAST: (span_x[1], -1.0),
        }[side]  # fmt: skip
        a = along[0]
        while along[1] - a >= style.lot_width_m[0]:
            lot = min(rng.uniform(*style.lot_width_m), along[1] - a)
            if rng.random() >= style.open_lot_prob:
                width = min(rng.uniform(*style.house_width_m), lot - 2.0)
                start = a + rng.uniform(1.0, lot - width - 1.0 + 1e-9)
                front = rng.uniform(*style.house_setback_m)
                back = front + rng.uniform(*style.house_depth_m)
                c0, c1 = sorted((edge + inward * front, edge + inward * back))
                h = rng.uniform(*style.house_height_m)
                houses.append((start, c0, start + width, c1, h) if horizontal
                              else (c0, start, c1, start + width, h))  # fmt: skip
                if rng.random() < style.yard_tree_prob:
                    t_along = a + rng.uniform(2.0, lot - 2.0)
                    t_across = edge + inward * rng.uniform(2.0, max(front - 1.5, 2.0))
                    trees.append((t_along, t_across) if horizontal else (t_across, t_along))
            a += lot
    return houses, trees


def street_trees(
    rng: np.random.Generator, layout: StreetLayout, sidewalk_m: float, spacing_m: float,
    bare: set[tuple[str, int, int, float]],
) -> list[tuple[float, float]]:  # fmt: skip
    """Trees on the sidewalks, every ``spacing_m`` on average, except on ``bare`` kerbs
    ('ew' or 'ns', line, segment, side)."""
    out: list[tuple[float, float]] = []
    for axis, lines, widths, cross, cross_w in (
        ("ew", layout.street_y, layout.width_y, layout.street_x, layout.width_x),
        ("ns", layout.street_x, layout.width_x, layout.street_y, layout.width_y),
    ):
        for i, (line, width) in enumerate(zip(lines, widths, strict=True)):
            for j in range(len(cross) - 1):
                lo = cross[j] + cross_w[j] / 2 + sidewalk_m + 3.0
                hi = cross[j + 1] - cross_w[j + 1] / 2 - sidewalk_m - 3.0
                for side in (-1.0, 1.0):
                    if (axis, i, j, side) in bare or hi <= lo:
                        continue
                    n = rng.poisson((hi - lo) / spacing_m)
                    across = line + side * (width / 2 + sidewalk_m * 0.6)
                    for a in np.sort(rng.uniform(lo, hi, n)):
                        out.append((a, across) if axis == "ew" else (across, a))
    return out


def bare_kerbs(
    layout: StreetLayout, open_: set[tuple[int, int, str]]
) -> set[tuple[str, int, int, float]]:
    """The kerbs ('ew' / 'ns', line, segment, side -1 / +1) in front of open block sides."""
    out: set[tuple[str, int, int, float]] = set()
    for i, j, side in open_:
        if side == NORTH:  # the street north of block (i, j) is line j, its south kerb
            out.add(("ew", j, i - 1, -1.0))
        elif side == SOUTH:
            out.add(("ew", j - 1, i - 1, 1.0))
        elif side == EAST:
            out.add(("ns", i, j - 1, -1.0))
        else:
            out.add(("ns", i - 1, j - 1, 1.0))
    return out


def fill_suburb(
    rng: np.random.Generator,
    sink: BoxCollector,
    layout: StreetLayout,
    blocks: list[tuple[int, int]],
    style: SuburbStyle,
    sidewalk_m: float,
) -> None:
    """Houses, trees and kerb clutter on ``blocks`` and the kerbs in front of them."""
    open_ = open_sides(rng, layout, style.one_sided_prob)
    chosen = set(blocks)
    houses: list[tuple[float, float, float, float, float]] = []
    trees: list[tuple[float, float]] = []
    for i, j in blocks:
        mine = {side for (bi, bj, side) in open_ if (bi, bj) == (i, j)}
        h, t = suburb_block(rng, layout.spans_x[i], layout.spans_y[j], mine, style)
        houses += h
        trees += t
    # A kerb is bare if its block side is open or its block is not ours (another district).
    bare = bare_kerbs(layout, open_)
    nx, ny = len(layout.street_x) - 1, len(layout.street_y) - 1
    for j in range(ny + 1):
        for i in range(nx):
            for side, block in ((-1.0, (i + 1, j)), (1.0, (i + 1, j + 1))):
                if block not in chosen:
                    bare.add(("ew", j, i, side))
    for i in range(nx + 1):
        for j in range(ny):
            for side, block in ((-1.0, (i, j + 1)), (1.0, (i + 1, j + 1))):
                if block not in chosen:
                    bare.add(("ns", i, j, side))
    trees += street_trees(rng, layout, sidewalk_m, style.street_tree_spacing_m, bare)
    sink.add_rects(np.array(houses, dtype=np.float64))
    sink.add_trees(rng, np.array(trees, dtype=np.float64))
    add_clutter(
        rng, sink, layout, style.parked_cars_per_100m, style.pole_spacing_m,
        keep_ew=lambda line, seg, side: ("ew", line, seg, side) not in bare,
        keep_ns=lambda line, seg, side: ("ns", line, seg, side) not in bare,
    )  # fmt: skip


def build_suburb(
    rng: np.random.Generator, config: SynthConfig, style: SuburbStyle | None = None
) -> City:
    """A suburb world: sidewalk and outer band from ``config``, the rest from ``style``."""
    suburb = style or SuburbStyle()
    edges = (config.sidewalk_m, config.outer_band_m)
    blocks = (suburb.blocks_x, suburb.blocks_y)
    return build_world(
        rng, blocks, suburb.block_m, suburb.street_width_m, edges,
        lambda r, sink, layout, on: fill_suburb(r, sink, layout, on, suburb, config.sidewalk_m),
    )  # fmt: skip
