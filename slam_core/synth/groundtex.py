"""The procedural colour of the ground: asphalt, lane markings, patches, kerbs, sidewalks.

World frame: x east, y north, metres; the ground is the plane z = 0. Colours are RGB in
0..255 (float64 before rounding). The pattern is a pure function of the street grid, the
sidewalk width and an integer seed, evaluated by hashing lattice cells, so the renderer
(``stereo.py``), the truth raster and the metrics all see exactly the same ground.

Content, by precedence (later layers cover earlier ones):

- lots (the ground between sidewalks and buildings): green-brown with noise;
- sidewalks: 0.5 m paving tiles with per-tile shade and dark joints;
- kerbs: a light concrete band of ``kerb_m`` at each road edge;
- road asphalt: grey with grain at 6, 0.7, 0.18 and 0.06 m;
- coloured squares and dark manhole discs on a hashed 5 m lattice, and long painted
  areas (red, green or blue) along the kerb side of street segments;
- white markings outside intersections: dashed centre line (3 m dash, 5 m gap), solid
  edge lines 0.4 m inside each road edge, dashed lane dividers on wide streets, zebra
  crossings and stop lines (on the incoming lane, right-hand traffic) at each crossing.

Every edge and every noise octave is box-filtered over a footprint (metres): the
renderer passes the ground footprint of a pixel, the truth raster its cell size, so a
cell's truth is the mean colour over the cell and distant texture does not alias.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numba as nb
import numpy as np

from slam_core.errors import GeometryError, ParameterError
from slam_core.io.truth_texture import (
    GroundTruthTexture,
    read_truth_texture,
)
from slam_core.synth.world import City

LOT, SIDEWALK, KERB, ROAD = 0, 1, 2, 3  # ground kinds (ground_kind)
KERB_M = 0.25

_M32 = 0xFFFFFFFF
_INV32 = 1.0 / 4294967296.0
# Colour palettes (RGB): coloured squares, painted areas.
_SQUARE_RGB = np.array(
    [[180, 50, 45], [45, 85, 175], [55, 150, 75], [215, 185, 50], [220, 120, 40], [130, 70, 150]],
    dtype=np.float64,
)
_PAINT_RGB = np.array([[150, 62, 58], [72, 128, 84], [70, 90, 140]], dtype=np.float64)
_WHITE = (228.0, 228.0, 222.0)


# A GroundLayout as numba takes it (a dataclass cannot be passed in): street_x, width_x,
# street_y, width_y, sidewalk_m, kerb_m, seed.
GroundArgs = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, float, int]


@dataclass(frozen=True)
class GroundLayout:
    """What the ground pattern depends on.

    ``street_x`` (nx,) x of the north-south street centre lines and ``width_x`` (nx,) their
    widths; ``street_y`` / ``width_y`` likewise for east-west streets (world frame, m).
    ``sidewalk_m``: sidewalk width beyond the road edge including the kerb (m); ``seed``:
    the pattern's integer seed (0 <= seed < 2**31).
    """

    street_x: np.ndarray
    width_x: np.ndarray
    street_y: np.ndarray
    width_y: np.ndarray
    sidewalk_m: float
    seed: int
    kerb_m: float = KERB_M

    def __post_init__(self) -> None:
        for name in ("street_x", "width_x", "street_y", "width_y"):
            value = np.ascontiguousarray(getattr(self, name), dtype=np.float64)
            if value.ndim != 1 or value.size == 0:
                raise ParameterError(f"GroundLayout.{name} must be a non-empty 1-D array")
            object.__setattr__(self, name, value)
        if self.street_x.shape != self.width_x.shape or self.street_y.shape != self.width_y.shape:
            raise ParameterError("GroundLayout: one width per street line")
        if np.any(self.width_x <= 0) or np.any(self.width_y <= 0):
            raise ParameterError("GroundLayout: street widths must be positive")
        if not 0 < self.kerb_m < self.sidewalk_m:
            raise ParameterError("GroundLayout: need 0 < kerb_m < sidewalk_m")
        if not 0 <= self.seed < 2**31:
            raise ParameterError("GroundLayout: seed must be in [0, 2**31)")

    @staticmethod
    def from_city(city: City, sidewalk_m: float, seed: int) -> GroundLayout:
        """The layout of ``city``'s street grid (already in the world frame)."""
        return GroundLayout(
            city.street_x, city.width_x, city.street_y, city.width_y, sidewalk_m, seed
        )

    def kernel_args(self) -> GroundArgs:
        """The layout as the compiled functions take it (see ``GroundArgs``)."""
        return (
            self.street_x, self.width_x, self.street_y, self.width_y,
            float(self.sidewalk_m), float(self.kerb_m), int(self.seed),
        )  # fmt: skip

    def to_json(self) -> dict[str, Any]:
        """Plain JSON-able dict; :meth:`from_json` rebuilds the identical layout."""
        return {
            "street_x_m": self.street_x.tolist(),
            "width_x_m": self.width_x.tolist(),
            "street_y_m": self.street_y.tolist(),
            "width_y_m": self.width_y.tolist(),
            "sidewalk_m": self.sidewalk_m,
            "kerb_m": self.kerb_m,
            "seed": self.seed,
        }

    @staticmethod
    def from_json(data: dict[str, Any]) -> GroundLayout:
        return GroundLayout(
            np.array(data["street_x_m"], dtype=np.float64),
            np.array(data["width_x_m"], dtype=np.float64),
            np.array(data["street_y_m"], dtype=np.float64),
            np.array(data["width_y_m"], dtype=np.float64),
            float(data["sidewalk_m"]),
            int(data["seed"]),
            float(data["kerb_m"]),
        )


# --- compiled pattern ---------------------------------------------------------------


@nb.njit(cache=True, inline="always", error_model="numpy")
def _mix(h: int) -> int:
    # 32-bit integer finaliser ("lowbias32"); int64 products wrap, the mask keeps 32 bits.
    h &= _M32
    h ^= h >> 16
    h = (h * 0x7FEB352D) & _M32
    h ^= h >> 15
    h = (h * 0x846CA68B) & _M32
    h ^= h >> 16
    return h


@nb.njit(cache=True, inline="always", error_model="numpy")
def hash3(a: int, b: int, seed: int) -> int:
    """32-bit hash of two lattice indices and a seed (one finaliser round over a linear
    combination with odd multipliers: cheap, and plenty for a texture)."""
    return _mix(a * 0x8DA6B343 + b * 0xD8163841 + seed * 0xCB1AB31F + 0x2545F491)


@nb.njit(cache=True, inline="always", error_model="numpy")
def unit(h: int) -> float:
    """A 32-bit hash as a number in [0, 1)."""
    return h * _INV32


@nb.njit(cache=True, inline="always", error_model="numpy")
def value_noise(x: float, y: float, wavelength: float, seed: int) -> float:
    """Smooth value noise in [-1, 1] with lattice spacing ``wavelength`` (m)."""
    gx, gy = x / wavelength, y / wavelength
    fx0, fy0 = np.floor(gx), np.floor(gy)
    fx, fy = gx - fx0, gy - fy0
    i, j = int(fx0), int(fy0)
    sx, sy = fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy)
    a = unit(hash3(i, j, seed))
    b = unit(hash3(i + 1, j, seed))
    c = unit(hash3(i, j + 1, seed))
    d = unit(hash3(i + 1, j + 1, seed))
    top = a + (b - a) * sx
    bottom = c + (d - c) * sx
    return 2.0 * (top + (bottom - top) * sy) - 1.0


@nb.njit(cache=True, inline="always", error_model="numpy")
def octave_weight(footprint: float, wavelength: float) -> float:
    """Weight of a noise octave seen over ``footprint`` metres: 1 when it is well
    resolved, fading to 0 by the Nyquist limit (footprint = half the wavelength)."""
    return min(max(2.0 - 4.0 * footprint / wavelength, 0.0), 1.0)


@nb.njit(cache=True, inline="always", error_model="numpy")
def _octave(x: float, y: float, footprint: float, wavelength: float, seed: int) -> float:
    # One noise octave, faded out (and not evaluated) once the footprint cannot resolve it.
    w = octave_weight(footprint, wavelength)
    if w <= 0.0:
        return 0.0
    return w * value_noise(x, y, wavelength, seed)


@nb.njit(cache=True, inline="always", error_model="numpy")
def band(d: float, lo: float, hi: float, footprint: float) -> float:
    """Fraction of the interval [d - f/2, d + f/2] inside [lo, hi] (indicator at f = 0)."""
    if footprint <= 1e-9:
        return 1.0 if lo <= d < hi else 0.0
    a, b = d - 0.5 * footprint, d + 0.5 * footprint
    # Wholly inside or outside (nearly always): no division.
    if a >= lo and b <= hi:
        return 1.0
    if b <= lo or a >= hi:
        return 0.0
    return (min(b, hi) - max(a, lo)) / footprint


@nb.njit(cache=True, inline="always", error_model="numpy")
def periodic_band(d: float, period: float, length: float, footprint: float) -> float:
    """Box-filtered coverage of a pattern that is on for [0, length) of every period."""
    if footprint >= period:
        return length / period
    m = d - np.floor(d / period) * period
    return (
        band(m, 0.0, length, footprint)
        + band(m, period, period + length, footprint)
        + band(m, -period, length - period, footprint)
    )


@nb.njit(cache=True, inline="always", error_model="numpy")
def _nearest(v: float, lines: np.ndarray) -> int:
    best, index = np.inf, 0
    for k in range(lines.shape[0]):
        d = abs(v - lines[k])
        if d < best:
            best, index = d, k
    return index


@nb.njit(cache=True, error_model="numpy")
def _street_marks(
    along: float,
    across: float,
    half: float,
    cross_d: float,
    cross_half: float,
    incoming_sign: float,
    street: int,
    seed: int,
    fp: float,
) -> float:
    """White-marking coverage of one street at (along, across) metres from its centre
    line, before the crossing is cut out; ``cross_d``: along-distance to the nearest
    crossing's centre line. Each mark is tested only where it can reach (cheap tests)."""
    side = abs(across)
    reach = 0.5 * fp
    divider = 0.5 * (half - 0.4) if half >= 7.5 else -1.0
    mark = 0.0
    if side <= 0.075 + reach or (divider > 0.0 and abs(side - divider) <= 0.075 + reach):
        phase = 8.0 * unit(hash3(street, 7, seed + 17))
        dash = periodic_band(along + phase, 8.0, 3.0, fp)
        mark = dash * band(across, -0.075, 0.075, fp)
        if divider > 0.0:
            mark = max(mark, dash * band(side, divider - 0.075, divider + 0.075, fp))
    if side >= half - 0.55 - reach:
        mark = max(mark, band(side, half - 0.55, half - 0.4, fp))
    gap = abs(cross_d)
    if gap <= cross_half + 5.0 + reach:
        zebra = band(gap, cross_half + 1.0, cross_half + 4.0, fp)
        if zebra > 0.0:
            stripes = periodic_band(across + 0.25, 1.0, 0.5, fp)
            mark = max(mark, zebra * stripes * band(across, -half + 0.6, half - 0.6, fp))
        stop = band(gap, cross_half + 4.6, cross_half + 5.0, fp)
        if stop > 0.0:
            lane = across * (incoming_sign if cross_d > 0 else -incoming_sign)
            mark = max(mark, stop * band(lane, 0.0, half - 0.55, fp))
    return mark


@nb.njit(cache=True, error_model="numpy")
def _painted_area(
    along: float, across: float, half: float, street: int, seed: int, fp: float
) -> tuple[float, int]:
    """Coverage and palette index of a long painted area along the kerb side."""
    if abs(across) < half - 2.6 - 0.5 * fp:
        return 0.0, 0
    q = int(np.floor(along / 30.0))
    h = hash3(street, q, seed + 211)
    if unit(h) >= 0.3:
        return 0.0, 0
    h = _mix(h + 1)
    a0 = q * 30.0 + 2.0 + 10.0 * unit(h)
    h = _mix(h + 1)
    a1 = a0 + 6.0 + 10.0 * unit(h)
    h = _mix(h + 1)
    side = 1.0 if unit(h) < 0.5 else -1.0
    h = _mix(h + 1)
    colour = int(unit(h) * 3.0)
    cover = band(along, a0, a1, fp) * band(side * across, half - 2.6, half - 0.6, fp)
    return 0.85 * cover, colour


# Over 80 lines on purpose: the layers of the ground pattern in precedence order, one
# compiled function evaluated per pixel (a call per layer would cost per pixel).
@nb.njit(cache=True, error_model="numpy")
def ground_rgb(
    x: float,
    y: float,
    fp: float,
    ground: GroundArgs,
) -> tuple[float, float, float, int]:
    """Ground colour (r, g, b in 0..255) at world (x, y) metres averaged over a footprint
    of ``fp`` metres, and the ground kind at the point (LOT, SIDEWALK, KERB, ROAD)."""
    street_x, width_x, street_y, width_y, sidewalk, kerb, seed = ground
    i = _nearest(x, street_x)
    j = _nearest(y, street_y)
    ax, hx = x - street_x[i], 0.5 * width_x[i]  # across the north-south street i
    ay, hy = y - street_y[j], 0.5 * width_y[j]  # across the east-west street j
    a_road = max(band(ay, -hy, hy, fp), band(ax, -hx, hx, fp))
    a_kerb = max(band(ay, -hy - kerb, hy + kerb, fp), band(ax, -hx - kerb, hx + kerb, fp))
    a_walk = max(
        band(ay, -hy - sidewalk, hy + sidewalk, fp), band(ax, -hx - sidewalk, hx + sidewalk, fp)
    )
    kind = LOT
    if abs(ax) < hx + sidewalk or abs(ay) < hy + sidewalk:
        kind = SIDEWALK
    if abs(ax) < hx + kerb or abs(ay) < hy + kerb:
        kind = KERB
    if abs(ax) < hx or abs(ay) < hy:
        kind = ROAD

    # Layers from the bottom; one fully covered by the next is not evaluated.
    r = g = b = 0.0
    if a_walk < 1.0:  # lot: green-brown soil
        n = 1.0 + 0.12 * value_noise(x, y, 2.0, seed + 1)
        fine = _octave(x, y, fp, 0.3, seed + 2) * 10.0 + _octave(x, y, fp, 0.08, seed + 3) * 8.0
        r, g, b = 92.0 * n + fine, 104.0 * n + fine, 68.0 * n + 0.8 * fine
    if a_walk > 0.0 and a_kerb < 1.0:
        # Paving tiles of 0.5 m: per-tile shade, dark joints.
        ti, tj = int(np.floor(x / 0.5)), int(np.floor(y / 0.5))
        shade = 1.0 + 0.16 * (unit(hash3(ti, tj, seed + 5)) - 0.5) * octave_weight(fp, 0.5)
        mx, my = x - 0.5 * ti, y - 0.5 * tj
        joint = 1.0 - periodic_band(mx - 0.02, 0.5, 0.46, fp) * periodic_band(
            my - 0.02, 0.5, 0.46, fp
        )
        shade *= 1.0 - 0.35 * joint
        grain = 6.0 * _octave(x, y, fp, 0.08, seed + 6)
        wr, wg, wb = 158.0 * shade + grain, 132.0 * shade + grain, 118.0 * shade
        r += (wr - r) * a_walk
        g += (wg - g) * a_walk
        b += (wb - b) * a_walk
    if a_kerb > 0.0 and a_road < 1.0:
        kv = 176.0 + 8.0 * _octave(x, y, fp, 0.1, seed + 7)
        r += (kv + 2.0 - r) * a_kerb
        g += (kv - g) * a_kerb
        b += (kv - 6.0 - b) * a_kerb
    if a_road > 0.0:
        v = 88.0 * (1.0 + 0.10 * value_noise(x, y, 6.0, seed + 11))
        v += 7.0 * _octave(x, y, fp, 0.7, seed + 12)
        v += 11.0 * _octave(x, y, fp, 0.18, seed + 13)
        v += 10.0 * _octave(x, y, fp, 0.06, seed + 14)
        cr, cg, cb = v, v, v * 1.04

        # Coloured squares and manholes on a 5 m lattice (each inside its own cell).
        ci, cj = int(np.floor(x / 5.0)), int(np.floor(y / 5.0))
        h = hash3(ci, cj, seed + 101)
        if unit(h) < 0.3:
            h = _mix(h + 1)
            px = (ci + 0.2 + 0.6 * unit(h)) * 5.0
            h = _mix(h + 1)
            py = (cj + 0.2 + 0.6 * unit(h)) * 5.0
            h = _mix(h + 1)
            square = unit(h) < 0.7
            h = _mix(h + 1)
            size = unit(h)
            h = _mix(h + 1)
            if square:
                half = 0.3 + 0.5 * size
                alpha = band(x - px, -half, half, fp) * band(y - py, -half, half, fp)
                k = int(unit(h) * 6.0)
                cr += (_SQUARE_RGB[k, 0] - cr) * alpha
                cg += (_SQUARE_RGB[k, 1] - cg) * alpha
                cb += (_SQUARE_RGB[k, 2] - cb) * alpha
            else:
                radius = 0.3 + 0.1 * size
                dist = np.hypot(x - px, y - py)
                alpha = band(dist, -1.0, radius, fp)
                ring = band(dist, radius - 0.12, radius - 0.06, fp)
                mv = 58.0 + 40.0 * ring
                cr += (mv - cr) * alpha
                cg += (mv - cg) * alpha
                cb += (mv + 4.0 - cb) * alpha

        # Painted areas and white markings, each street outside the crossing road.
        on_ew = band(ay, -hy, hy, fp)
        on_ns = band(ax, -hx, hx, fp)
        for street in range(2):
            if street == 0:
                along, across, half, on = x, ay, hy, on_ew
                cross_d, cross_half, incoming = x - street_x[i], hx, 1.0
                index = j
            else:
                along, across, half, on = y, ax, hx, on_ns
                cross_d, cross_half, incoming = y - street_y[j], hy, -1.0
                index = 1000 + i
            if on <= 0.0:
                continue
            outside = on * (1.0 - band(cross_d, -cross_half, cross_half, fp))
            if outside <= 0.0:
                continue
            paint, k = _painted_area(along, across, half, index, seed, fp)
            paint *= outside
            if paint > 0.0:
                cr += (_PAINT_RGB[k, 0] - cr) * paint
                cg += (_PAINT_RGB[k, 1] - cg) * paint
                cb += (_PAINT_RGB[k, 2] - cb) * paint
            mark = outside * _street_marks(
                along, across, half, cross_d, cross_half, incoming, index, seed, fp
            )
            if mark > 0.0:
                mark *= 0.92 + 0.08 * _octave(x, y, fp, 0.25, seed + 19)
                cr += (_WHITE[0] - cr) * mark
                cg += (_WHITE[1] - cg) * mark
                cb += (_WHITE[2] - cb) * mark
        r += (cr - r) * a_road
        g += (cg - g) * a_road
        b += (cb - b) * a_road
    return r, g, b, kind


@nb.njit(cache=True, parallel=True, error_model="numpy")
def _ground_many(
    xy: np.ndarray,
    fp: float,
    ground: GroundArgs,
) -> tuple[np.ndarray, np.ndarray]:
    n = xy.shape[0]
    rgb = np.empty((n, 3), np.float64)
    kinds = np.empty(n, np.int8)
    for p in nb.prange(n):
        r, g, b, kind = ground_rgb(xy[p, 0], xy[p, 1], fp, ground)
        rgb[p, 0], rgb[p, 1], rgb[p, 2] = r, g, b
        kinds[p] = kind
    return rgb, kinds


def _evaluate(
    xy: np.ndarray, layout: GroundLayout, footprint_m: float
) -> tuple[np.ndarray, np.ndarray]:
    points = np.ascontiguousarray(xy, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2:
        raise GeometryError(f"ground points must be (N, 2), got {points.shape}")
    if not footprint_m >= 0:
        raise GeometryError("footprint_m must be >= 0")
    return _ground_many(points, float(footprint_m), layout.kernel_args())


def ground_colour(xy: np.ndarray, layout: GroundLayout, footprint_m: float = 0.0) -> np.ndarray:
    """(N, 3) float64 RGB (0..255, unrounded) of the ground at (N, 2) world points (m).

    ``footprint_m``: the size of the square each colour is averaged over (0 = the colour
    at the point; the truth raster uses its cell size).
    """
    return _evaluate(xy, layout, footprint_m)[0]


def ground_kind(xy: np.ndarray, layout: GroundLayout) -> np.ndarray:
    """(N,) int8 kind of the ground at (N, 2) world points (m): LOT, SIDEWALK, KERB, ROAD."""
    return _evaluate(xy, layout, 0.0)[1]


@nb.njit(cache=True, parallel=True, error_model="numpy")
def _raster(
    known: np.ndarray,
    i0: int,
    j0: int,
    res: float,
    ground: GroundArgs,
) -> tuple[np.ndarray, np.ndarray]:
    h, w = known.shape  # rows = j (y up), columns = i (x)
    rgb = np.zeros((h, w, 3), np.uint8)
    road = np.zeros((h, w), np.bool_)
    for row in nb.prange(h):
        y = (j0 + row + 0.5) * res
        for col in range(w):
            if not known[row, col]:
                continue
            x = (i0 + col + 0.5) * res
            r, g, b, kind = ground_rgb(x, y, res, ground)
            rgb[row, col, 0] = min(max(round(r), 0), 255)
            rgb[row, col, 1] = min(max(round(g), 0), 255)
            rgb[row, col, 2] = min(max(round(b), 0), 255)
            road[row, col] = kind == ROAD
    return rgb, road


def truth_texture(
    layout: GroundLayout, path_xy: np.ndarray, resolution_m: float, band_m: float
) -> GroundTruthTexture:
    """The true ground colour of every cell within ``band_m`` metres of a path.

    ``path_xy``: (P, 2) consecutive world points of the driven path (m), e.g. the true
    vehicle positions; the grid covers their bounding box grown by ``band_m``, on cells
    aligned to multiples of ``resolution_m``.
    """
    path = np.asarray(path_xy, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] != 2 or path.shape[0] == 0:
        raise GeometryError(f"path_xy must be (P, 2) with P >= 1, got {path.shape}")
    if resolution_m <= 0 or band_m <= 0:
        raise GeometryError("resolution_m and band_m must be positive")
    lo = np.floor((path.min(axis=0) - band_m) / resolution_m).astype(np.int64)
    hi = np.ceil((path.max(axis=0) + band_m) / resolution_m).astype(np.int64)
    w, h = int(hi[0] - lo[0]), int(hi[1] - lo[1])
    # Distance of each cell centre to the path polyline, by a distance transform of the
    # path drawn into the grid (rows = y up here; flipped to north-up at the end).
    canvas = np.full((h, w), 255, np.uint8)
    shift = 4  # sub-cell precision of the drawn polyline
    cells = (path / resolution_m - lo - 0.5) * (1 << shift)
    cv2.polylines(canvas, [np.rint(cells).astype(np.int32).reshape(-1, 1, 2)], False, 0,
                  thickness=1, lineType=cv2.LINE_8, shift=shift)  # fmt: skip
    distance = cv2.distanceTransform(canvas, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    known = distance * resolution_m <= band_m
    rgb, road = _raster(known, int(lo[0]), int(lo[1]), float(resolution_m), layout.kernel_args())
    return GroundTruthTexture(
        rgb=np.ascontiguousarray(rgb[::-1]),
        road=np.ascontiguousarray(road[::-1]),
        known=np.ascontiguousarray(known[::-1]),
        resolution_m=float(resolution_m),
        i0=int(lo[0]),
        j0=int(lo[1]),
        band_m=float(band_m),
    )


def read_ground_truth(root: Path) -> tuple[GroundLayout, GroundTruthTexture]:
    """The ground layout and truth raster a generated dataset folder ``root`` holds
    (``ground_truth_texture.json``, ``.npy`` and ``ground_truth_road_mask.npy``)."""
    meta, grid = read_truth_texture(root)
    return GroundLayout.from_json(meta["ground"]), grid
