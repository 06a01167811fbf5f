"""A city-like 3D world: a street grid with box buildings, parked cars and poles.

World frame: x east, y north, z up, metres; the ground is the plane z = 0. Streets run
along x and y between irregularly spaced centre lines, so blocks differ in size and the
scan matcher has no repeating pattern to alias on; each block is split into lots holding
buildings of varied footprint, setback and height (some lots stay empty).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam_core.synth.config import SynthConfig
from slam_core.synth.raycast import box_table

BUILDING, PARKED_CAR, POLE = 0, 1, 2

CAR_HALF = (2.25, 0.9)  # half length and width of a parked car, m
CAR_Z = (0.15, 1.5)  # underbody clearance to roof, m
POLE_HALF = 0.15


@dataclass(frozen=True)
class City:
    """Street grid and static obstacles.

    ``street_x`` (nx+1,) x of the north-south street centre lines and ``width_x`` their
    widths; ``street_y`` / ``width_y`` likewise for east-west streets (m).
    ``boxes`` (K, 8) box table (see ``raycast.box_table``), ``kinds`` (K,) int8 of
    BUILDING / PARKED_CAR / POLE.
    """

    street_x: np.ndarray
    street_y: np.ndarray
    width_x: np.ndarray
    width_y: np.ndarray
    boxes: np.ndarray
    kinds: np.ndarray

    def shifted(self, dx: float, dy: float) -> City:
        """The same city translated by (dx, dy) metres."""
        boxes = self.boxes.copy()
        boxes[:, 0] += dx
        boxes[:, 1] += dy
        return City(
            self.street_x + dx, self.street_y + dy, self.width_x, self.width_y, boxes, self.kinds
        )

    def count(self, kind: int) -> int:
        return int(np.count_nonzero(self.kinds == kind))


def _street_lines(
    rng: np.random.Generator, n_blocks: int, config: SynthConfig
) -> tuple[np.ndarray, np.ndarray]:
    spacing = rng.uniform(config.block_min_m, config.block_max_m, n_blocks)
    lines = np.concatenate([[0.0], np.cumsum(spacing)])
    widths = rng.uniform(config.street_width_min_m, config.street_width_max_m, n_blocks + 1)
    return lines, widths


def _block_spans(
    lines: np.ndarray, widths: np.ndarray, config: SynthConfig
) -> list[tuple[float, float]]:
    """Built-up intervals between streets along one axis, plus the outer bands."""
    edge = widths / 2.0 + config.sidewalk_m
    spans = [(lines[0] - edge[0] - config.outer_band_m, lines[0] - edge[0])]
    spans += [(lines[i] + edge[i], lines[i + 1] - edge[i + 1]) for i in range(len(lines) - 1)]
    spans.append((lines[-1] + edge[-1], lines[-1] + edge[-1] + config.outer_band_m))
    return spans


def _split(rng: np.random.Generator, lo: float, hi: float, config: SynthConfig) -> list[float]:
    """Cut [lo, hi] into lots of lot_min..lot_max metres; returns the cut positions."""
    cuts = [lo]
    while hi - cuts[-1] > config.lot_max_m:
        remaining = hi - cuts[-1]
        size = rng.uniform(config.lot_min_m, min(config.lot_max_m, remaining - config.lot_min_m))
        cuts.append(cuts[-1] + size)
    cuts.append(hi)
    return cuts


def _buildings(
    rng: np.random.Generator,
    spans_x: list[tuple[float, float]],
    spans_y: list[tuple[float, float]],
    config: SynthConfig,
) -> list[tuple[float, float, float, float, float]]:
    """Rows [x0, y0, x1, y1, height] of axis-aligned buildings, one per non-empty lot."""
    out = []
    log_h = np.log([config.building_height_min_m, config.building_height_max_m])
    for x_lo, x_hi in spans_x:
        for y_lo, y_hi in spans_y:
            # Split rows along x first, then each row along y on its own cuts, so lot
            # boundaries do not line up across the whole block.
            xs = _split(rng, x_lo, x_hi, config)
            for a, b in zip(xs[:-1], xs[1:], strict=True):
                ys = _split(rng, y_lo, y_hi, config)
                for c, d in zip(ys[:-1], ys[1:], strict=True):
                    if rng.random() < config.empty_lot_prob:
                        continue
                    inset = rng.uniform(0.3, max(config.setback_max_m, 0.31), 4)
                    x0, x1 = a + inset[0], b - inset[1]
                    y0, y1 = c + inset[2], d - inset[3]
                    if x1 - x0 < 3.0 or y1 - y0 < 3.0:
                        continue
                    height = float(np.exp(rng.uniform(*log_h)))
                    out.append((x0, y0, x1, y1, height))
    return out


def _kerbside(
    rng: np.random.Generator,
    lines: np.ndarray,
    widths: np.ndarray,
    cross_lines: np.ndarray,
    cross_widths: np.ndarray,
    config: SynthConfig,
) -> tuple[list[tuple[float, float]], list[tuple[float, float]]]:
    """Parked cars and poles along the streets of one axis, as (along, across) positions.

    ``lines``: centre lines of the streets (their fixed coordinate); ``cross_lines``:
    the crossing streets, which bound each street segment.
    """
    cars: list[tuple[float, float]] = []
    poles: list[tuple[float, float]] = []
    for line, width in zip(lines, widths, strict=True):
        for j in range(len(cross_lines) - 1):
            # Keep intersections clear: no cars within the crossing street plus 8 m.
            lo = cross_lines[j] + cross_widths[j] / 2.0 + 8.0
            hi = cross_lines[j + 1] - cross_widths[j + 1] / 2.0 - 8.0
            if hi <= lo:
                continue
            for side in (-1.0, 1.0):
                n = rng.poisson((hi - lo) / 100.0 * config.parked_cars_per_100m)
                along = np.sort(rng.uniform(lo, hi, n))
                last = -np.inf
                for a in along:
                    if a - last >= 2 * CAR_HALF[0] + 1.5:
                        cars.append((a, line + side * (width / 2.0 - CAR_HALF[1] - 0.3)))
                        last = a
                if config.pole_spacing_m > 0:
                    a = lo + rng.uniform(0, config.pole_spacing_m)
                    while a < hi:
                        poles.append((a, line + side * (width / 2.0 + 0.5)))
                        a += config.pole_spacing_m * rng.uniform(0.7, 1.3)
    return cars, poles


def build_city(rng: np.random.Generator, config: SynthConfig) -> City:
    """A random city from ``config``'s street, lot and clutter settings."""
    street_x, width_x = _street_lines(rng, config.blocks_x, config)
    street_y, width_y = _street_lines(rng, config.blocks_y, config)
    spans_x = _block_spans(street_x, width_x, config)
    spans_y = _block_spans(street_y, width_y, config)
    rows = np.array(_buildings(rng, spans_x, spans_y, config), dtype=np.float64).reshape(-1, 5)

    centre = [(rows[:, :2] + rows[:, 2:4]) / 2.0]
    half = [(rows[:, 2:4] - rows[:, :2]) / 2.0]
    yaw = [np.zeros(len(rows))]
    z = [np.column_stack([np.zeros(len(rows)), rows[:, 4]])]
    kinds = [np.full(len(rows), BUILDING, np.int8)]

    # East-west streets (fixed y): along = x. North-south streets (fixed x): along = y.
    cars_ew, poles_ew = _kerbside(rng, street_y, width_y, street_x, width_x, config)
    cars_ns, poles_ns = _kerbside(rng, street_x, width_x, street_y, width_y, config)
    for items, swap, kind in (
        (cars_ew, False, PARKED_CAR),
        (cars_ns, True, PARKED_CAR),
        (poles_ew, False, POLE),
        (poles_ns, True, POLE),
    ):
        if not items:
            continue
        xy = np.array(items, dtype=np.float64)
        if swap:
            xy = xy[:, ::-1]
        n = len(xy)
        centre.append(xy)
        if kind == PARKED_CAR:
            # Cars parallel to the kerb, with a little misalignment.
            half.append(np.tile(CAR_HALF, (n, 1)))
            yaw.append((np.pi / 2 if swap else 0.0) + rng.normal(0.0, 0.03, n))
            z.append(np.tile(CAR_Z, (n, 1)))
        else:
            half.append(np.full((n, 2), POLE_HALF))
            yaw.append(np.zeros(n))
            z.append(np.column_stack([np.zeros(n), rng.uniform(5.0, 9.0, n)]))
        kinds.append(np.full(n, kind, np.int8))

    boxes = box_table(
        np.concatenate(centre), np.concatenate(half), np.concatenate(yaw), np.concatenate(z)
    )
    return City(street_x, street_y, width_x, width_y, boxes, np.concatenate(kinds))
