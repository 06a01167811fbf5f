"""The generated world: a street grid and the boxes that stand in it.

World frame: x east, y north, z up, metres; the ground is the plane z = 0. Every world
style (``worlds.py``) is a grid of streets along x and y; what differs is the spacing of
the streets and what stands on the blocks and along the kerbs. The builders live in
``world_city.py``, ``world_grid.py``, ``world_suburb.py``, ``world_mixed.py`` and
``world_lookalike.py``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

BUILDING, PARKED_CAR, POLE, TREE = 0, 1, 2, 3

CAR_HALF = (2.25, 0.9)  # half length and width of a parked car, m
CAR_Z = (0.15, 1.5)  # underbody clearance to roof, m
POLE_HALF = 0.15


@dataclass(frozen=True)
class City:
    """Street grid and static obstacles.

    ``street_x`` (nx+1,) x of the north-south street centre lines and ``width_x`` their
    widths; ``street_y`` / ``width_y`` likewise for east-west streets (m).
    ``boxes`` (K, 8) box table (see ``raycast.box_table``), ``kinds`` (K,) int8 of
    BUILDING / PARKED_CAR / POLE / TREE (a tree is two boxes: trunk and crown).
    ``circuit``: a scripted route, headings (0 east, 1 north, 2 west, 3 south) driven
    edge after edge in a cycle from the grid node ``circuit_start`` (indices into
    street_x, street_y); empty: the route is a random walk.
    """

    street_x: np.ndarray
    street_y: np.ndarray
    width_x: np.ndarray
    width_y: np.ndarray
    boxes: np.ndarray
    kinds: np.ndarray
    circuit: tuple[int, ...] = ()
    circuit_start: tuple[int, int] = (0, 0)

    def shifted(self, dx: float, dy: float) -> City:
        """The same city translated by (dx, dy) metres."""
        boxes = self.boxes.copy()
        boxes[:, 0] += dx
        boxes[:, 1] += dy
        return dataclasses.replace(
            self, street_x=self.street_x + dx, street_y=self.street_y + dy, boxes=boxes
        )

    def count(self, kind: int) -> int:
        return int(np.count_nonzero(self.kinds == kind))
