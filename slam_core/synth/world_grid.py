"""The ``grid`` world: long regular blocks lined by continuous, uniform facades.

What a lidar sees driving down one of its streets is two flat walls: every block is
ringed by buildings standing flush against each other on one facade line just behind the
sidewalk, with only the odd passage between them, and there are few poles and parked
cars. So a street offers almost no structure along its length; only intersections and
the rare gap fix the position along it (the hard case the city world hides).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from slam_core.errors import ParameterError
from slam_core.synth.blocks import Lots, Row, build_world
from slam_core.synth.config import SynthConfig
from slam_core.synth.world import City

Interval = tuple[float, float]


@dataclass(frozen=True)
class GridStyle:
    """Sizes of the grid world (metres; ranges are (low, high) drawn uniformly)."""

    blocks_x: int = 5
    blocks_y: int = 4
    block_m: Interval = (110.0, 150.0)  # street centre-line spacing
    street_width_m: Interval = (14.0, 18.0)
    setback_m: float = 0.5  # facade line behind the sidewalk
    depth_m: Interval = (14.0, 22.0)  # building depth from the facade
    building_length_m: Interval = (25.0, 90.0)
    height_m: Interval = (12.0, 35.0)
    gap_prob: float = 0.06  # chance of a passage between two neighbouring buildings
    gap_m: Interval = (4.0, 8.0)
    parked_cars_per_100m: float = 0.3
    pole_spacing_m: float = 150.0

    def __post_init__(self) -> None:
        if self.blocks_x < 1 or self.blocks_y < 1 or not 0 <= self.gap_prob < 1:
            raise ParameterError("GridStyle: need blocks >= 1 and gap_prob in [0, 1)")

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def facade_row(
    rng: np.random.Generator,
    along: Interval,
    across: Interval,
    horizontal: bool,
    style: GridStyle,
) -> list[Row]:
    """Buildings [x0, y0, x1, y1, height] standing flush along ``along`` (x if
    ``horizontal``, else y), each covering ``across``, with a rare passage between two."""
    rows = []
    a = along[0]
    while along[1] - a > 1.0:
        length = rng.uniform(*style.building_length_m)
        # Do not leave a sliver: the last building takes the rest of the row.
        b = along[1] if along[1] - (a + length) < style.building_length_m[0] else a + length
        height = rng.uniform(*style.height_m)
        if horizontal:
            rows.append((a, across[0], b, across[1], height))
        else:
            rows.append((across[0], a, across[1], b, height))
        a = b
        if rng.random() < style.gap_prob:
            a += rng.uniform(*style.gap_m)
    return rows


def grid_block(
    rng: np.random.Generator, span_x: Interval, span_y: Interval, style: GridStyle
) -> list[Row]:
    """A ring of facades around one block: south and north rows the block's full width,
    west and east rows between them; the courtyard inside stays empty."""
    s = style.setback_m
    x0, x1, y0, y1 = span_x[0] + s, span_x[1] - s, span_y[0] + s, span_y[1] - s
    depth = rng.uniform(*style.depth_m)
    depth = min(depth, (x1 - x0) / 2, (y1 - y0) / 2)
    rows = facade_row(rng, (x0, x1), (y0, y0 + depth), True, style)
    rows += facade_row(rng, (x0, x1), (y1 - depth, y1), True, style)
    if y1 - y0 > 2 * depth + 1.0:
        rows += facade_row(rng, (y0 + depth, y1 - depth), (x0, x0 + depth), False, style)
        rows += facade_row(rng, (y0 + depth, y1 - depth), (x1 - depth, x1), False, style)
    return rows


def grid_lots(style: GridStyle) -> Lots:
    """Facade rings (``grid_block``) and sparse clutter at ``style``'s densities."""
    return Lots(
        lambda r, sx, sy: grid_block(r, sx, sy, style),
        (style.parked_cars_per_100m, style.pole_spacing_m),
    )


def build_grid_world(
    rng: np.random.Generator, config: SynthConfig, style: GridStyle | None = None
) -> City:
    """A grid world: sidewalk and outer band from ``config``, the rest from ``style``."""
    style = style or GridStyle()
    edges = (config.sidewalk_m, config.outer_band_m)
    blocks = (style.blocks_x, style.blocks_y)
    return build_world(
        rng, blocks, style.block_m, style.street_width_m, edges, grid_lots(style).fill
    )
