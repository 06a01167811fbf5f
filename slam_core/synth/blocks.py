"""Building blocks shared by the world builders: street lines, block spans, kerbside
clutter, trees, and a collector that turns boxes into a ``City``.

Every world is a Manhattan street grid (the route, the ground texture and the stereo
renderer all assume one); worlds differ in the spacing of the streets and in what stands
on the blocks and along the kerbs. World frame: x east, y north, z up, metres.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from slam_core.synth.raycast import box_table
from slam_core.synth.world import BUILDING, CAR_HALF, CAR_Z, PARKED_CAR, POLE, POLE_HALF, TREE, City

# keep(line index, segment index, side -1 / +1) -> whether that kerb gets clutter
KeepSide = Callable[[int, int, float], bool]
Row = tuple[float, float, float, float, float]  # [x0, y0, x1, y1, height] of a building
# block_rows(rng, span_x, span_y) -> the buildings of one block
BlockRows = Callable[[np.random.Generator, tuple[float, float], tuple[float, float]], list[Row]]


@dataclass(frozen=True)
class StreetLayout:
    """The street grid: ``street_x`` (nx+1,) x of the north-south centre lines and
    ``width_x`` their widths, ``street_y`` / ``width_y`` for the east-west streets (m).
    ``spans_x`` / ``spans_y``: the built-up intervals between the streets' sidewalks,
    outer bands first and last (so block (i, j) is ``spans_x[i] x spans_y[j]``)."""

    street_x: np.ndarray
    width_x: np.ndarray
    street_y: np.ndarray
    width_y: np.ndarray
    spans_x: list[tuple[float, float]]
    spans_y: list[tuple[float, float]]


def street_lines(
    rng: np.random.Generator,
    n_blocks: int,
    spacing_m: tuple[float, float],
    width_m: tuple[float, float],
) -> tuple[np.ndarray, np.ndarray]:
    """Centre lines (n+1,) from 0 with spacings uniform in ``spacing_m``, and their widths."""
    spacing = rng.uniform(spacing_m[0], spacing_m[1], n_blocks)
    lines = np.concatenate([[0.0], np.cumsum(spacing)])
    widths = rng.uniform(width_m[0], width_m[1], n_blocks + 1)
    return lines, widths


def block_spans(
    lines: np.ndarray, widths: np.ndarray, sidewalk_m: float, outer_band_m: float
) -> list[tuple[float, float]]:
    """Built-up intervals between streets along one axis, plus the outer bands."""
    edge = widths / 2.0 + sidewalk_m
    spans = [(lines[0] - edge[0] - outer_band_m, lines[0] - edge[0])]
    spans += [(lines[i] + edge[i], lines[i + 1] - edge[i + 1]) for i in range(len(lines) - 1)]
    spans.append((lines[-1] + edge[-1], lines[-1] + edge[-1] + outer_band_m))
    return spans


def street_layout(
    street_x: np.ndarray,
    width_x: np.ndarray,
    street_y: np.ndarray,
    width_y: np.ndarray,
    sidewalk_m: float,
    outer_band_m: float,
) -> StreetLayout:
    return StreetLayout(
        street_x,
        width_x,
        street_y,
        width_y,
        block_spans(street_x, width_x, sidewalk_m, outer_band_m),
        block_spans(street_y, width_y, sidewalk_m, outer_band_m),
    )


def random_layout(
    rng: np.random.Generator,
    blocks: tuple[int, int],
    spacing_m: tuple[float, float],
    width_m: tuple[float, float],
    sidewalk_m: float,
    outer_band_m: float,
) -> StreetLayout:
    """A street grid of ``blocks`` (along x, along y) with random spacings and widths."""
    street_x, width_x = street_lines(rng, blocks[0], spacing_m, width_m)
    street_y, width_y = street_lines(rng, blocks[1], spacing_m, width_m)
    return street_layout(street_x, width_x, street_y, width_y, sidewalk_m, outer_band_m)


def all_blocks(layout: StreetLayout) -> list[tuple[int, int]]:
    """Every block (i, j) of the layout, outer bands included, x-major."""
    return [(i, j) for i in range(len(layout.spans_x)) for j in range(len(layout.spans_y))]


def kerbside(
    rng: np.random.Generator,
    lines: np.ndarray,
    widths: np.ndarray,
    cross_lines: np.ndarray,
    cross_widths: np.ndarray,
    cars_per_100m: float,
    pole_spacing_m: float,
    keep: KeepSide | None = None,
) -> tuple[list[tuple[float, float]], list[tuple[float, float]]]:
    """Parked cars and poles along the streets of one axis, as (along, across) positions.

    ``lines``: centre lines of the streets (their fixed coordinate); ``cross_lines``:
    the crossing streets, which bound each street segment. ``keep`` leaves a kerb bare
    (and draws nothing for it) when it returns False.
    """
    cars: list[tuple[float, float]] = []
    poles: list[tuple[float, float]] = []
    for i, (line, width) in enumerate(zip(lines, widths, strict=True)):
        for j in range(len(cross_lines) - 1):
            # Keep intersections clear: no cars within the crossing street plus 8 m.
            lo = cross_lines[j] + cross_widths[j] / 2.0 + 8.0
            hi = cross_lines[j + 1] - cross_widths[j + 1] / 2.0 - 8.0
            if hi <= lo:
                continue
            for side in (-1.0, 1.0):
                if keep is not None and not keep(i, j, side):
                    continue
                n = rng.poisson((hi - lo) / 100.0 * cars_per_100m)
                along = np.sort(rng.uniform(lo, hi, n))
                last = -np.inf
                for a in along:
                    if a - last >= 2 * CAR_HALF[0] + 1.5:
                        cars.append((a, line + side * (width / 2.0 - CAR_HALF[1] - 0.3)))
                        last = a
                if pole_spacing_m > 0:
                    a = lo + rng.uniform(0, pole_spacing_m)
                    while a < hi:
                        poles.append((a, line + side * (width / 2.0 + 0.5)))
                        a += pole_spacing_m * rng.uniform(0.7, 1.3)
    return cars, poles


@dataclass
class BoxCollector:
    """Boxes gathered kind by kind, in order, then packed into a ``City``."""

    centre: list[np.ndarray] = field(default_factory=list)
    half: list[np.ndarray] = field(default_factory=list)
    yaw: list[np.ndarray] = field(default_factory=list)
    z: list[np.ndarray] = field(default_factory=list)
    kinds: list[np.ndarray] = field(default_factory=list)

    def add(
        self, centre: np.ndarray, half: np.ndarray, yaw: np.ndarray, z: np.ndarray, kind: int
    ) -> None:
        """(n, 2) centres, (n, 2) half sizes, (n,) yaw (rad), (n, 2) [bottom, top] z, m."""
        self.centre.append(centre)
        self.half.append(half)
        self.yaw.append(yaw)
        self.z.append(z)
        self.kinds.append(np.full(len(centre), kind, np.int8))

    def add_rects(self, rows: np.ndarray, kind: int = BUILDING) -> None:
        """(n, 5) axis-aligned footprints [x0, y0, x1, y1, height] standing on the ground."""
        rows = np.asarray(rows, dtype=np.float64).reshape(-1, 5)
        self.add(
            (rows[:, :2] + rows[:, 2:4]) / 2.0,
            (rows[:, 2:4] - rows[:, :2]) / 2.0,
            np.zeros(len(rows)),
            np.column_stack([np.zeros(len(rows)), rows[:, 4]]),
            kind,
        )

    def add_cars(
        self, rng: np.random.Generator, cars: list[tuple[float, float]], swap: bool
    ) -> None:
        if not cars:
            return
        xy = _xy(cars, swap)
        n = len(xy)
        # Cars parallel to the kerb, with a little misalignment.
        yaw = (np.pi / 2 if swap else 0.0) + rng.normal(0.0, 0.03, n)
        self.add(xy, np.tile(CAR_HALF, (n, 1)), yaw, np.tile(CAR_Z, (n, 1)), PARKED_CAR)

    def add_poles(
        self, rng: np.random.Generator, poles: list[tuple[float, float]], swap: bool
    ) -> None:
        if not poles:
            return
        xy = _xy(poles, swap)
        n = len(xy)
        z = np.column_stack([np.zeros(n), rng.uniform(5.0, 9.0, n)])
        self.add(xy, np.full((n, 2), POLE_HALF), np.zeros(n), z, POLE)

    def add_trees(self, rng: np.random.Generator, xy: np.ndarray) -> None:
        """A trunk and a crown (a box rotated at random) at each of (n, 2) positions."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        n = len(xy)
        if n == 0:
            return
        crown_half = rng.uniform(1.5, 3.0, (n, 1))
        crown_z = np.column_stack([rng.uniform(2.2, 3.2, n), rng.uniform(6.0, 10.0, n)])
        self.add(
            xy,
            np.full((n, 2), 0.2),
            np.zeros(n),
            np.column_stack([np.zeros(n), crown_z[:, 0]]),
            TREE,
        )
        self.add(xy, np.tile(crown_half, (1, 2)), rng.uniform(0, np.pi / 2, n), crown_z, TREE)

    def city(self, layout: StreetLayout) -> City:
        boxes = box_table(
            np.concatenate(self.centre),
            np.concatenate(self.half),
            np.concatenate(self.yaw),
            np.concatenate(self.z),
        )
        return City(
            layout.street_x,
            layout.street_y,
            layout.width_x,
            layout.width_y,
            boxes,
            np.concatenate(self.kinds),
        )


def _xy(items: list[tuple[float, float]], swap: bool) -> np.ndarray:
    xy = np.array(items, dtype=np.float64)
    return xy[:, ::-1] if swap else xy


# fill(rng, sink, layout, blocks) -> puts a district's boxes on ``blocks`` into ``sink``
Fill = Callable[[np.random.Generator, BoxCollector, StreetLayout, list[tuple[int, int]]], None]


@dataclass(frozen=True)
class Lots:
    """A district of buildings on lots: ``block_rows`` draws the buildings of one block,
    ``clutter`` is (parked cars per 100 m, pole spacing m) along its kerbs."""

    block_rows: BlockRows
    clutter: tuple[float, float]

    def fill(
        self,
        rng: np.random.Generator,
        sink: BoxCollector,
        layout: StreetLayout,
        blocks: list[tuple[int, int]],
        keep_ew: KeepSide | None = None,
        keep_ns: KeepSide | None = None,
    ) -> None:
        """The buildings on each of ``blocks`` (indices into the layout's spans), then
        the clutter on the kerbs ``keep_*`` select (all when None)."""
        spans = [(layout.spans_x[i], layout.spans_y[j]) for i, j in blocks]
        rows = [row for sx, sy in spans for row in self.block_rows(rng, sx, sy)]
        sink.add_rects(np.array(rows, dtype=np.float64))
        add_clutter(rng, sink, layout, *self.clutter, keep_ew, keep_ns)


def build_world(
    rng: np.random.Generator,
    blocks: tuple[int, int],
    spacing_m: tuple[float, float],
    width_m: tuple[float, float],
    edges_m: tuple[float, float],
    fill: Fill,
) -> City:
    """A one-district world: a :func:`random_layout` (``edges_m``: sidewalk and outer band
    widths) with ``fill`` on all its blocks."""
    layout = random_layout(rng, blocks, spacing_m, width_m, *edges_m)
    sink = BoxCollector()
    fill(rng, sink, layout, all_blocks(layout))
    return sink.city(layout)


def add_clutter(
    rng: np.random.Generator,
    sink: BoxCollector,
    layout: StreetLayout,
    cars_per_100m: float,
    pole_spacing_m: float,
    keep_ew: KeepSide | None = None,
    keep_ns: KeepSide | None = None,
) -> None:
    """Parked cars and poles along every street (east-west first), into ``sink``."""
    density = (cars_per_100m, pole_spacing_m)
    ew = (layout.street_y, layout.width_y, layout.street_x, layout.width_x)
    ns = (layout.street_x, layout.width_x, layout.street_y, layout.width_y)
    cars_ew, poles_ew = kerbside(rng, *ew, *density, keep_ew)
    cars_ns, poles_ns = kerbside(rng, *ns, *density, keep_ns)
    sink.add_cars(rng, cars_ew, False)
    sink.add_cars(rng, cars_ns, True)
    sink.add_poles(rng, poles_ew, False)
    sink.add_poles(rng, poles_ns, True)
