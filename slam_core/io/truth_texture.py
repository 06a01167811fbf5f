"""The true ground colour a generated drive stores (``slam synth`` writes it, the texture
stage scores against it): the files, the raster and its reader. Here, below the generator,
so the core reads it without importing ``synth/``."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from slam_core.errors import DatasetError

# Files of a generated dataset's ground truth texture (see GroundTruthTexture.metadata).
TRUTH_TEXTURE = "ground_truth_texture.npy"
TRUTH_TEXTURE_META = "ground_truth_texture.json"
TRUTH_ROAD_MASK = "ground_truth_road_mask.npy"


@dataclass(frozen=True)
class GroundTruthTexture:
    """The true ground colour on a grid of square cells around a driven path.

    ``rgb`` (H, W, 3) uint8: mean colour over each cell; ``road`` (H, W) bool: the cell
    centre is on the road surface; ``known`` (H, W) bool: the cell centre lies within
    ``band_m`` of the path (``rgb`` and ``road`` are 0 / False elsewhere). Row 0 is the
    highest y (north up), column 0 the lowest x, as ``TextureMap.mean_image``: cell
    (row r, col c) covers x in [(i0 + c) res, (i0 + c + 1) res) and y in
    [(j0 + H - 1 - r) res, (j0 + H - r) res), the cells of ``TextureMap`` (floor(xy / res)).
    """

    rgb: np.ndarray
    road: np.ndarray
    known: np.ndarray
    resolution_m: float
    i0: int
    j0: int
    band_m: float

    def metadata(self) -> dict[str, Any]:
        """JSON description of the grid (file ``ground_truth_texture.json``)."""
        h, w = self.road.shape
        res = self.resolution_m
        return {
            "resolution_m": res,
            "shape": [h, w],
            "origin_xy_m": [self.i0 * res, self.j0 * res],
            "cell_index_origin": [self.i0, self.j0],
            "indexing": (
                "row 0 = highest y (north up), column 0 = lowest x; cell (row r, col c) "
                "covers x in [(i0 + c) res, (i0 + c + 1) res), y in [(j0 + H - 1 - r) res, "
                "(j0 + H - r) res), world frame of the first vehicle pose, metres; "
                "origin_xy_m is the lower-left corner of the grid"
            ),
            "colour": "RGB uint8, mean over the cell",
            "band_m": self.band_m,
            "known": (
                "cells within band_m of the driven path, each with a nonzero colour; the "
                "others are 0 and not road"
            ),
            "files": {"texture": TRUTH_TEXTURE, "road_mask": TRUTH_ROAD_MASK},
        }


def read_truth_texture(root: Path) -> tuple[dict[str, Any], GroundTruthTexture]:
    """The metadata (``ground_truth_texture.json``, with the generator's ground layout under
    ``ground``) and the truth raster a generated dataset folder ``root`` holds."""
    try:
        meta = json.loads((root / TRUTH_TEXTURE_META).read_text())
        rgb = np.load(root / TRUTH_TEXTURE)
        road = np.load(root / TRUTH_ROAD_MASK)
    except FileNotFoundError as exc:
        raise DatasetError("no ground truth texture (not a generated drive with images)",
                           file=exc.filename) from None  # fmt: skip
    shape = tuple(meta["shape"])
    if rgb.shape != (*shape, 3) or road.shape != shape:
        raise DatasetError(f"truth arrays do not have the shape {shape}", file=root)
    i0, j0 = meta["cell_index_origin"]
    grid = GroundTruthTexture(
        rgb=rgb,
        road=road.astype(bool),
        known=rgb.any(axis=2),
        resolution_m=float(meta["resolution_m"]),
        i0=int(i0),
        j0=int(j0),
        band_m=float(meta["band_m"]),
    )
    return meta, grid
