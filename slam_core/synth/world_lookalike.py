"""The ``lookalike`` world: a small lattice of identical blocks.

Every block carries the same buildings at the same places, every street segment the
same parked cars and poles, and the streets are equally wide and equally spaced; the
outer band is a ring of the same blocks, with the streets' stubs through it. So every
intersection looks exactly like every other to a 2D lidar within a block's distance
(about 75 m), and a scan matcher that
trusts appearance alone would close a loop between two different intersections. The
route is scripted (``LookalikeStyle.circuit``): laps round a row of blocks, so a drive
passes several identical intersections within a minute and comes back to each one
lap later, true revisits and false look-alikes in one drive (the back end's test case).
"""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from slam_core.errors import ParameterError
from slam_core.synth.blocks import BoxCollector, kerbside, street_layout
from slam_core.synth.config import SynthConfig
from slam_core.synth.world import CAR_HALF, CAR_Z, PARKED_CAR, POLE, POLE_HALF, City
from slam_core.synth.world_city import city_block


@dataclass(frozen=True)
class LookalikeStyle:
    """Lattice of ``blocks_x`` x ``blocks_y`` driven blocks, ``block_m`` between street
    centre lines, streets ``street_width_m`` wide (metres)."""

    blocks_x: int = 3
    blocks_y: int = 2
    block_m: float = 90.0
    street_width_m: float = 14.0
    # The route: a lap round the southern row of blocks, east along street_y[0] through
    # three identical intersections, back west along street_y[1], again and again.
    circuit: tuple[int, ...] = (0, 0, 0, 1, 2, 2, 2, 3)

    def __post_init__(self) -> None:
        if self.blocks_x < 1 or self.blocks_y < 1:
            raise ParameterError("LookalikeStyle: need at least one block each way")
        if self.block_m < self.street_width_m + 40.0:
            raise ParameterError("LookalikeStyle: blocks too short for the streets")
        headings = np.array(self.circuit, dtype=np.int64)
        visited = np.cumsum(np.array([(1, 0), (0, 1), (-1, 0), (0, -1)])[headings], axis=0)
        if (
            len(headings) == 0
            or headings[0] != 0
            or np.any(visited[-1] != 0)
            or visited.min() < 0
            or visited[:, 0].max() > self.blocks_x
            or visited[:, 1].max() > self.blocks_y
            or np.any((headings - np.roll(headings, 1)) % 4 == 2)
        ):
            raise ParameterError(
                "LookalikeStyle: circuit must start eastwards from node (0, 0), stay on "
                "the grid, close and never U-turn"
            )

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def build_lookalike(
    rng: np.random.Generator, config: SynthConfig, style: LookalikeStyle | None = None
) -> City:
    """A lattice world; the one block layout is a city block from ``config``'s lot
    fields, the one kerb pattern from its clutter densities."""
    style = style or LookalikeStyle()
    street_x = style.block_m * np.arange(style.blocks_x + 1, dtype=np.float64)
    street_y = style.block_m * np.arange(style.blocks_y + 1, dtype=np.float64)
    width_x = np.full(len(street_x), style.street_width_m)
    width_y = np.full(len(street_y), style.street_width_m)
    side = style.block_m - style.street_width_m - 2.0 * config.sidewalk_m
    layout = street_layout(street_x, width_x, street_y, width_y, config.sidewalk_m, side)

    template = np.array(city_block(rng, (0.0, side), (0.0, side), config)).reshape(-1, 5)
    rows = [
        template + np.array([x0, y0, x0, y0, 0.0])
        for x0, _ in layout.spans_x
        for y0, _ in layout.spans_y
    ]
    sink = BoxCollector()
    sink.add_rects(np.concatenate(rows))

    # One street segment's kerbs (along from 0 at one crossing, across from its centre
    # line), copied onto every segment of both axes, also the stubs that run on through
    # the outer band, so the edge intersections look like the inner ones.
    w = style.street_width_m
    cars, poles = kerbside(rng, np.zeros(1), np.array([w]), np.array([0.0, style.block_m]),
                           np.array([w, w]), config.parked_cars_per_100m,
                           config.pole_spacing_m)  # fmt: skip
    car_xy = np.array(cars, dtype=np.float64).reshape(-1, 2)
    car_yaw = rng.normal(0.0, 0.03, len(car_xy))
    pole_xy = np.array(poles, dtype=np.float64).reshape(-1, 2)
    pole_top = rng.uniform(5.0, 9.0, len(pole_xy))
    for lines, cross, swap in ((street_y, street_x, False), (street_x, street_y, True)):
        for line in lines:
            for start in np.concatenate([[cross[0] - style.block_m], cross]):
                for xy, is_car in ((car_xy, True), (pole_xy, False)):
                    if len(xy) == 0:
                        continue
                    placed = xy + np.array([start, line])
                    placed = placed[:, ::-1] if swap else placed
                    n = len(placed)
                    if is_car:
                        sink.add(placed, np.tile(CAR_HALF, (n, 1)),
                                 car_yaw + (np.pi / 2 if swap else 0.0),
                                 np.tile(CAR_Z, (n, 1)), PARKED_CAR)  # fmt: skip
                    else:
                        sink.add(placed, np.full((n, 2), POLE_HALF), np.zeros(n),
                                 np.column_stack([np.zeros(n), pole_top]), POLE)  # fmt: skip
    return dataclasses.replace(sink.city(layout), circuit=style.circuit, circuit_start=(0, 0))
