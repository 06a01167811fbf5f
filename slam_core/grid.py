"""A log-odds occupancy grid that grows with the area seen: square tiles in a pool.

World cell ``(ix, iy) = floor((x, y) / resolution)`` covers
``[ix * res, (ix + 1) * res) x [iy * res, (iy + 1) * res)``; its centre is
``((ix + 0.5) * res, (iy + 0.5) * res)``. Cells are grouped in tiles of ``tile x tile``
cells; a small table, grown on demand, maps tile coordinates to a tile id in the pool, so
memory is in proportion to the tiles rays have touched, not to a fixed square. The layout
is what the compiled kernels in ``slam_core.kernels`` index.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from slam_core.errors import GeometryError, ParameterError


@dataclass(frozen=True)
class DenseMap:
    """A dense copy of a grid's seen region.

    ``log_odds``: (H, W) float32, row ``r`` = cell ``iy = iy0 + r``, column ``c`` = cell
    ``ix = ix0 + c`` (row 0 is the lowest y). ``origin``: (2,) world (x, y) of the lower-left
    corner of cell (row 0, col 0), metres. Unknown cells hold 0.
    """

    log_odds: np.ndarray
    origin: np.ndarray
    resolution: float
    ix0: int
    iy0: int

    def world_to_index(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) world points (m) to (..., 2) int64 [row, col] of this array."""
        cells = np.floor(np.asarray(xy, dtype=np.float64) / self.resolution).astype(np.int64)
        return np.stack([cells[..., 1] - self.iy0, cells[..., 0] - self.ix0], axis=-1)


class TiledGrid:
    """Growable log-odds grid; arrays are public so the kernels and ``state_dict`` use them.

    ``table``: (TY, TX) int32 tile ids (-1 = unseen) for tile coordinates
    ``(ty0 + row, tx0 + col)``; ``pool``: (capacity, tile, tile) float32 log-odds, of which
    the first ``n_tiles`` are in use (the rest are zero).
    """

    def __init__(self, resolution: float, tile_size: int = 64) -> None:
        if not resolution > 0:
            raise ParameterError(f"grid resolution must be > 0 m, got {resolution}")
        if tile_size < 1 or tile_size & (tile_size - 1):
            raise ParameterError(f"tile_size must be a power of 2, got {tile_size}")
        self.resolution = float(resolution)
        self.tile_size = int(tile_size)
        self.shift = self.tile_size.bit_length() - 1
        self.table = np.full((0, 0), -1, dtype=np.int32)
        self.ty0 = 0
        self.tx0 = 0
        self.pool = np.zeros((0, tile_size, tile_size), dtype=np.float32)
        self.n_tiles_arr = np.zeros(1, dtype=np.int64)

    # --- coordinates -----------------------------------------------------------------
    def world_to_cell(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) world points [x, y] in metres to (..., 2) int64 cells [ix, iy]."""
        return np.floor(np.asarray(xy, dtype=np.float64) / self.resolution).astype(np.int64)

    def cell_to_world(self, cells: np.ndarray) -> np.ndarray:
        """(..., 2) int cells [ix, iy] to (..., 2) world cell centres [x, y] in metres."""
        return (np.asarray(cells, dtype=np.float64) + 0.5) * self.resolution

    @property
    def n_tiles(self) -> int:
        return int(self.n_tiles_arr[0])

    @property
    def memory_bytes(self) -> int:
        """Bytes held by the pool and the table."""
        return int(self.pool.nbytes + self.table.nbytes)

    def kernel_args(self) -> tuple[float, int, np.ndarray, int, int, np.ndarray]:
        """``(resolution, shift, table, ty0, tx0, pool)``: the map as the compiled kernels
        read it (``kernels.correlate``, ``support_mask``, ``likelihood.field_window``); taken
        afresh for each call, since ``reserve`` replaces the table and the pool."""
        return (self.resolution, self.shift, self.table, self.ty0, self.tx0, self.pool)

    # --- growth ----------------------------------------------------------------------
    def reserve(self, x_min: float, y_min: float, x_max: float, y_max: float) -> None:
        """Make every cell of the world box writable by ``kernels.update_map``.

        Grows the tile table to cover the box (with slack so growth is rare) and the pool
        so it can take one new tile per tile of the box. Tiles are only allocated when a
        ray touches them.
        """
        # ``world_to_cell`` on Python floats (the same division and floor): this runs once
        # per mapped scan, where numpy's per-call cost was most of its time
        res, shift = self.resolution, self.shift
        tx_lo, ty_lo = math.floor(x_min / res) >> shift, math.floor(y_min / res) >> shift
        tx_hi, ty_hi = math.floor(x_max / res) >> shift, math.floor(y_max / res) >> shift
        self._cover_tiles(tx_lo, ty_lo, tx_hi, ty_hi)
        need = self.n_tiles + (tx_hi - tx_lo + 1) * (ty_hi - ty_lo + 1)
        if need > self.pool.shape[0]:
            capacity = max(need, 2 * self.pool.shape[0], 64)
            pool = np.zeros((capacity, self.tile_size, self.tile_size), dtype=np.float32)
            pool[: self.n_tiles] = self.pool[: self.n_tiles]
            self.pool = pool

    def _cover_tiles(self, tx_lo: int, ty_lo: int, tx_hi: int, ty_hi: int) -> None:
        th, tw = self.table.shape
        inside = tx_lo >= self.tx0 and ty_lo >= self.ty0
        if th and inside and tx_hi < self.tx0 + tw and ty_hi < self.ty0 + th:
            return
        if th == 0:
            old_lo = (tx_lo, ty_lo)
            old_hi = (tx_hi, ty_hi)
        else:
            old_lo = (self.tx0, self.ty0)
            old_hi = (self.tx0 + tw - 1, self.ty0 + th - 1)
        lo_x, lo_y = min(tx_lo, old_lo[0]), min(ty_lo, old_lo[1])
        hi_x, hi_y = max(tx_hi, old_hi[0]), max(ty_hi, old_hi[1])
        # Slack of half the span (at least 8 tiles) on every side that had to grow.
        slack_x = max(8, (hi_x - lo_x + 1) // 2)
        slack_y = max(8, (hi_y - lo_y + 1) // 2)
        if th == 0 or tx_lo < old_lo[0]:
            lo_x -= slack_x
        if th == 0 or ty_lo < old_lo[1]:
            lo_y -= slack_y
        if th == 0 or tx_hi > old_hi[0]:
            hi_x += slack_x
        if th == 0 or ty_hi > old_hi[1]:
            hi_y += slack_y
        table = np.full((hi_y - lo_y + 1, hi_x - lo_x + 1), -1, dtype=np.int32)
        if th:
            r0, c0 = self.ty0 - lo_y, self.tx0 - lo_x
            table[r0 : r0 + th, c0 : c0 + tw] = self.table
        self.table, self.tx0, self.ty0 = table, lo_x, lo_y

    # --- reading ---------------------------------------------------------------------
    def values_at_cells(self, cells: np.ndarray) -> np.ndarray:
        """(M, 2) int cells [ix, iy] to (M,) float32 log-odds (0 where unknown)."""
        cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
        out = np.zeros(cells.shape[0], dtype=np.float32)
        if self.table.size == 0:
            return out
        tx = (cells[:, 0] >> self.shift) - self.tx0
        ty = (cells[:, 1] >> self.shift) - self.ty0
        inside = (tx >= 0) & (ty >= 0) & (tx < self.table.shape[1]) & (ty < self.table.shape[0])
        tile = np.full(cells.shape[0], -1, dtype=np.int64)
        tile[inside] = self.table[ty[inside], tx[inside]]
        ok = tile >= 0
        m = self.tile_size - 1
        out[ok] = self.pool[tile[ok], cells[ok, 1] & m, cells[ok, 0] & m]
        return out

    def to_dense(self) -> DenseMap:
        """Dense copy of the bounding box of all allocated tiles (see ``DenseMap``)."""
        ts = self.tile_size
        rows, cols = np.nonzero(self.table >= 0)
        if rows.size == 0:
            return DenseMap(np.zeros((0, 0), np.float32), np.zeros(2), self.resolution, 0, 0)
        r_lo, c_lo = rows.min(), cols.min()
        n_rows, n_cols = rows.max() - r_lo + 1, cols.max() - c_lo + 1
        out = np.zeros((n_rows * ts, n_cols * ts), dtype=np.float32)
        # every tile in one assignment, through a (tile row, tile col, y, x) view: a loop
        # over the tiles held the GIL (the render draws the map on a thread)
        blocks = out.reshape(n_rows, ts, n_cols, ts).transpose(0, 2, 1, 3)
        blocks[rows - r_lo, cols - c_lo] = self.pool[self.table[rows, cols]]
        ix0 = int((self.tx0 + c_lo) * ts)
        iy0 = int((self.ty0 + r_lo) * ts)
        origin = np.array([ix0, iy0], dtype=np.float64) * self.resolution
        return DenseMap(out, origin, self.resolution, ix0, iy0)

    # --- state -----------------------------------------------------------------------
    def state_dict(self) -> dict[str, np.ndarray]:
        """The grid as numpy arrays (only the used tiles of the pool)."""
        return {
            "grid_resolution": np.array(self.resolution),
            "grid_tile_size": np.array(self.tile_size, dtype=np.int64),
            "grid_table": self.table.copy(),
            "grid_origin": np.array([self.tx0, self.ty0], dtype=np.int64),
            "grid_pool": self.pool[: self.n_tiles].copy(),
        }

    @classmethod
    def from_state_dict(cls, d: dict[str, np.ndarray]) -> TiledGrid:
        """Inverse of ``state_dict``."""
        grid = cls(float(d["grid_resolution"]), int(d["grid_tile_size"]))
        pool = np.asarray(d["grid_pool"], dtype=np.float32)
        table = np.asarray(d["grid_table"], dtype=np.int32)
        if pool.ndim != 3 or pool.shape[1:] != (grid.tile_size, grid.tile_size):
            raise GeometryError(f"grid pool has shape {pool.shape}, tile {grid.tile_size}")
        if table.size and table.max() >= pool.shape[0]:
            raise GeometryError("grid table refers to tiles the pool does not hold")
        grid.table = table.copy()
        grid.tx0, grid.ty0 = (int(v) for v in d["grid_origin"])
        grid.pool = pool.copy()
        grid.n_tiles_arr[0] = pool.shape[0]
        return grid
