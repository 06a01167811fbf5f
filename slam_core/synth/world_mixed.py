"""The ``mixed`` world: districts of the city, grid and suburb styles side by side.

The street grid is cut along x into districts of a few block columns each, one per
style in a random order; each district's blocks have that style's spacing along x and
its buildings, houses, trees and kerb clutter, so one drive crosses from irregular
city blocks to uniform facades to open suburb streets and back.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from slam_core.errors import ParameterError
from slam_core.synth.blocks import BoxCollector, KeepSide, street_layout
from slam_core.synth.config import SynthConfig
from slam_core.synth.world import City
from slam_core.synth.world_city import city_lots
from slam_core.synth.world_grid import GridStyle, grid_lots
from slam_core.synth.world_suburb import SuburbStyle, fill_suburb

Interval = tuple[float, float]
DISTRICT_STYLES = ("city", "grid", "suburb")


@dataclass(frozen=True)
class MixedStyle:
    """Layout of the mixed world: ``district_blocks`` block columns per style."""

    district_blocks: int = 2
    blocks_y: int = 4
    block_y_m: Interval = (110.0, 130.0)  # north-south spacing, shared by all districts
    street_width_m: Interval = (12.0, 16.0)

    def __post_init__(self) -> None:
        if self.district_blocks < 1 or self.blocks_y < 1:
            raise ParameterError("MixedStyle: need at least one block per district and row")

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def _keep_columns(columns: set[int]) -> tuple[KeepSide, KeepSide]:
    """Kerb selectors for the streets in front of the block columns ``columns``."""

    def keep_ew(line: int, segment: int, side: float) -> bool:
        return segment + 1 in columns  # east-west segment s runs along block column s + 1

    def keep_ns(line: int, segment: int, side: float) -> bool:
        return (line if side < 0 else line + 1) in columns  # west kerb faces column `line`

    return keep_ew, keep_ns


def build_mixed(
    rng: np.random.Generator, config: SynthConfig, style: MixedStyle | None = None
) -> tuple[City, list[str]]:
    """A mixed world and the style of each block column (west to east); district order
    and block sizes are drawn from ``rng``, the city districts use ``config``'s city
    fields, the others ``GridStyle()`` / ``SuburbStyle()``."""
    style = style or MixedStyle()
    grid, suburb = GridStyle(), SuburbStyle()
    order = [DISTRICT_STYLES[k] for k in rng.permutation(len(DISTRICT_STYLES))]
    spacing_range = {
        "city": (config.block_min_m, config.block_max_m),
        "grid": grid.block_m,
        "suburb": suburb.block_m,
    }
    column_style = [name for name in order for _ in range(style.district_blocks)]
    spacing_x = [rng.uniform(*spacing_range[name]) for name in column_style]
    street_x = np.concatenate([[0.0], np.cumsum(spacing_x)])
    street_y = np.concatenate([[0.0], np.cumsum(rng.uniform(*style.block_y_m, style.blocks_y))])
    width_x = rng.uniform(*style.street_width_m, len(street_x))
    width_y = rng.uniform(*style.street_width_m, len(street_y))
    layout = street_layout(
        street_x, width_x, street_y, width_y, config.sidewalk_m, config.outer_band_m
    )
    # Span column k (1..n) is block column k - 1; the outer bands join their neighbours.
    span_style = [column_style[0], *column_style, column_style[-1]]
    sink = BoxCollector()
    rows_j = range(len(layout.spans_y))
    for name in order:
        columns = {k for k, s in enumerate(span_style) if s == name}
        blocks = [(i, j) for i in sorted(columns) for j in rows_j]
        keep_ew, keep_ns = _keep_columns(columns)
        if name == "city":
            city_lots(config).fill(rng, sink, layout, blocks, keep_ew, keep_ns)
        elif name == "grid":
            grid_lots(grid).fill(rng, sink, layout, blocks, keep_ew, keep_ns)
        else:
            fill_suburb(rng, sink, layout, blocks, suburb, config.sidewalk_m)
    return sink.city(layout), column_style
