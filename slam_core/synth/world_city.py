"""The ``city`` world: an irregular street grid with box buildings, parked cars and poles.

Streets run along x and y between irregularly spaced centre lines, so blocks differ in
size and the scan matcher has no repeating pattern to alias on; each block is split into
lots holding buildings of varied footprint, setback and height (some lots stay empty).
All sizes come from ``SynthConfig``'s city fields (``blocks_*``, ``block_*``, ``lot_*``,
``setback_max_m``, ``building_height_*``, ``empty_lot_prob``, ``parked_cars_per_100m``,
``pole_spacing_m``).
"""

from __future__ import annotations

import math

import numpy as np

from slam_core.synth.blocks import Lots, Row, build_world
from slam_core.synth.config import SynthConfig
from slam_core.synth.world import City


def _split(rng: np.random.Generator, lo: float, hi: float, config: SynthConfig) -> list[float]:
    """Cut [lo, hi] into lots of lot_min..lot_max metres; returns the cut positions."""
    cuts = [lo]
    while hi - cuts[-1] > config.lot_max_m:
        remaining = hi - cuts[-1]
        size = rng.uniform(config.lot_min_m, min(config.lot_max_m, remaining - config.lot_min_m))
        cuts.append(cuts[-1] + size)
    cuts.append(hi)
    return cuts


def city_block(
    rng: np.random.Generator,
    span_x: tuple[float, float],
    span_y: tuple[float, float],
    config: SynthConfig,
) -> list[Row]:
    """Axis-aligned buildings of one block, one per non-empty lot."""
    out = []
    log_h = (math.log(config.building_height_min_m), math.log(config.building_height_max_m))
    # Split rows along x first, then each row along y on its own cuts, so lot
    # boundaries do not line up across the whole block.
    xs = _split(rng, span_x[0], span_x[1], config)
    for a, b in zip(xs[:-1], xs[1:], strict=True):
        ys = _split(rng, span_y[0], span_y[1], config)
        for c, d in zip(ys[:-1], ys[1:], strict=True):
            if rng.random() < config.empty_lot_prob:
                continue
            inset = rng.uniform(0.3, max(config.setback_max_m, 0.31), 4)
            x0, x1 = a + inset[0], b - inset[1]
            y0, y1 = c + inset[2], d - inset[3]
            if x1 - x0 < 3.0 or y1 - y0 < 3.0:
                continue
            height = math.exp(rng.uniform(*log_h))
            out.append((x0, y0, x1, y1, height))
    return out


def city_lots(config: SynthConfig) -> Lots:
    """City lots (``city_block``), parked cars and poles at ``config``'s densities."""
    return Lots(
        lambda r, sx, sy: city_block(r, sx, sy, config),
        (config.parked_cars_per_100m, config.pole_spacing_m),
    )


def build_city(rng: np.random.Generator, config: SynthConfig) -> City:
    """A random city from ``config``'s street, lot and clutter settings."""
    return build_world(
        rng, (config.blocks_x, config.blocks_y), (config.block_min_m, config.block_max_m),
        (config.street_width_min_m, config.street_width_max_m),
        (config.sidewalk_m, config.outer_band_m), city_lots(config).fill,
    )  # fmt: skip
