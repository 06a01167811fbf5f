"""What makes a map picture readable: a scale bar, a legend, start and end markers, a caption.

Pictures are (H, W, 3) uint8 RGB, north up. Text is OpenCV's built-in Hershey font, so the
pixels do not depend on the fonts installed on the machine (a run's bytes stay the same).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

# Colours (RGB): the paper's scheme (occupied white, free black, path red) plus distinct
# colours for cells never seen, the dead-reckoned path and the markers.
COLOURS = {
    "unknown": (70, 70, 110),
    "free": (0, 0, 0),
    "occupied": (255, 255, 255),
    "path": (255, 40, 40),
    "dead_reckoning": (60, 160, 255),
    "start": (40, 220, 40),
    "end": (255, 210, 0),
}
LEGEND = (
    ("occupied", "occupied"),
    ("free", "free"),
    ("unknown", "unknown"),
    ("path", "SLAM path"),
    ("dead_reckoning", "dead reckoning"),
    ("start", "start"),
    ("end", "end"),
)
STRIP_BACKGROUND = (235, 235, 235)
INK = (20, 20, 20)
FONT = cv2.FONT_HERSHEY_SIMPLEX
MIN_STRIP_WIDTH = 640  # pixels: narrower maps get a wider strip, padded with "unknown"


def wall_thickness(side_px: int) -> int:
    """Pixels a wall is drawn with: >= 2, more for large pictures, so that a picture shown
    scaled down to a screen (about 1200 px) still shows every wall."""
    return max(2, round(side_px / 1200))


def thicken_walls(occupied: np.ndarray, thickness: int) -> np.ndarray:
    """(H, W) bool occupied mask dilated to ``thickness`` pixels (1 = unchanged)."""
    if thickness <= 1 or not occupied.any():
        return occupied
    kernel = np.ones((thickness, thickness), np.uint8)
    return np.asarray(cv2.dilate(occupied.astype(np.uint8), kernel), bool)


def nice_length(max_m: float) -> float:
    """The largest 1, 2 or 5 x 10^k metres not above ``max_m`` (a scale bar's length)."""
    if max_m <= 0:
        return 0.0
    power = 10.0 ** math.floor(math.log10(max_m))
    for mult in (5.0, 2.0, 1.0):
        if mult * power <= max_m:
            return mult * power
    return power


def _metres(length: float) -> str:
    return f"{length / 1000:g} km" if length >= 1000 else f"{length:g} m"


def paint_texture(
    img: np.ndarray,
    origin: np.ndarray,
    cell: float,
    tex_rgb: np.ndarray,
    tex_mask: np.ndarray,
    tex_origin: tuple[float, float],
    tex_cell: float,
    where: np.ndarray | None = None,
    band_pixels: int = 1 << 20,
) -> None:
    """Paint the texture into a map picture, sampled at each pixel's centre.

    img: (H, W, 3) RGB with row 0 = lowest y, pixels ``cell`` m from world ``origin``;
    tex_*: ``TextureMap.mean_image`` (north up) and its cell size. Only pixels the texture
    covers are painted, and of those only ``where`` ((H, W) bool) when given. Rows are
    painted in bands of about ``band_pixels`` pixels.
    """
    height, width = img.shape[:2]
    # A pixel's texture column depends on its column only and its texture row on its row
    # only; bands of rows keep the (rows, width) index arrays small on a city's map.
    x = origin[0] + (np.arange(width) + 0.5) * cell
    tc = np.floor((x - tex_origin[0]) / tex_cell).astype(np.int64)
    col_ok = (tc >= 0) & (tc < tex_rgb.shape[1])
    band = max(1, band_pixels // max(width, 1))
    for r0 in range(0, height, band):
        r1 = min(height, r0 + band)
        y = origin[1] + (np.arange(r0, r1) + 0.5) * cell
        tr = tex_rgb.shape[0] - 1 - np.floor((y - tex_origin[1]) / tex_cell).astype(np.int64)
        ok = col_ok[None, :] & ((tr >= 0) & (tr < tex_rgb.shape[0]))[:, None]
        if where is not None:
            ok &= where[r0:r1]
        rr, cc = np.nonzero(ok)
        hit = tex_mask[tr[rr], tc[cc]]
        img[r0 + rr[hit], cc[hit]] = tex_rgb[tr[rr[hit]], tc[cc[hit]]]


def draw_markers(img: np.ndarray, start_px: np.ndarray, end_px: np.ndarray) -> None:
    """A filled circle at the start and a filled square at the end, (col, row) pixels."""
    size = max(4, round(max(img.shape[:2]) / 150))
    x0, y0 = (int(v) for v in start_px)
    x1, y1 = (int(v) for v in end_px)
    cv2.rectangle(img, (x1 - size, y1 - size), (x1 + size, y1 + size), COLOURS["end"], -1)
    cv2.rectangle(img, (x1 - size, y1 - size), (x1 + size, y1 + size), INK, 1)
    cv2.circle(img, (x0, y0), size, COLOURS["start"], -1, lineType=cv2.LINE_AA)
    cv2.circle(img, (x0, y0), size, INK, 1, lineType=cv2.LINE_AA)


def _text_scale(width: int) -> tuple[float, int, int]:
    """Font scale, stroke and line height for a strip ``width`` pixels wide."""
    scale = max(0.5, min(2.5, width / 1100))
    stroke = max(1, round(scale * 1.6))
    line = int(round(32 * scale))
    return scale, stroke, line


def _scale_bar(strip: np.ndarray, x: int, y: int, cell_m: float, max_px: int, scale: float,
               stroke: int) -> int:  # fmt: skip
    """Draw a black-and-white scale bar at (x, y) (its baseline); returns its right end."""
    length = nice_length(max_px * cell_m)
    px = max(1, round(length / cell_m))
    height = max(6, round(10 * scale))
    half = px // 2
    cv2.rectangle(strip, (x, y - height), (x + half, y), INK, -1)
    cv2.rectangle(strip, (x + half, y - height), (x + px, y), (255, 255, 255), -1)
    cv2.rectangle(strip, (x, y - height), (x + px, y), INK, 1)
    label = _metres(length)
    cv2.putText(strip, label, (x + px + 8, y), FONT, scale, INK, stroke, cv2.LINE_AA)
    (w, _), _ = cv2.getTextSize(label, FONT, scale, stroke)
    return x + px + 8 + w


def annotate(img: np.ndarray, cell_m: float, caption: str = "", legend: bool = True) -> np.ndarray:
    """The picture with a strip below it: scale bar (``cell_m`` metres per pixel), caption
    and, if ``legend``, one swatch per map colour. The map's pixels are not changed: the
    strip is appended, and the map is padded (unknown colour) on the right when it is
    narrower than the strip."""
    h, w = img.shape[:2]
    width = max(w, MIN_STRIP_WIDTH)
    scale, stroke, line = _text_scale(width)
    pad = line // 3
    # Lay out the legend entries in rows that fit the width.
    entries: list[list[tuple[str, str, int]]] = [[]]
    swatch = line // 2
    x = pad
    for key, label in LEGEND if legend else ():
        (tw, _), _ = cv2.getTextSize(label, FONT, scale, stroke)
        item = swatch + pad // 2 + tw + 2 * pad
        if x + item > width and entries[-1]:
            entries.append([])
            x = pad
        entries[-1].append((key, label, x))
        x += item
    rows = 1 + (len(entries) if legend else 0)
    strip = np.empty((rows * line + pad, width, 3), np.uint8)
    strip[:] = STRIP_BACKGROUND
    baseline = line - pad
    end = _scale_bar(strip, pad, baseline, cell_m, min(w, width) // 4, scale, stroke)
    if caption:
        cv2.putText(strip, caption, (end + 3 * pad, baseline), FONT, scale, INK, stroke,
                    cv2.LINE_AA)  # fmt: skip
    for r, row in enumerate(entries if legend else []):
        y = (r + 2) * line - pad
        for key, label, x0 in row:
            top = y - swatch
            cv2.rectangle(strip, (x0, top), (x0 + swatch, y), COLOURS[key], -1)
            cv2.rectangle(strip, (x0, top), (x0 + swatch, y), INK, 1)
            cv2.putText(strip, label, (x0 + swatch + pad // 2, y), FONT, scale, INK, stroke,
                        cv2.LINE_AA)  # fmt: skip
    canvas = np.empty((h + strip.shape[0], width, 3), np.uint8)
    canvas[:h, :w] = img
    canvas[:h, w:] = COLOURS["unknown"]  # filling only the padding: a city map is 28 MB
    canvas[h:] = strip
    return canvas


def two_colours(mask: np.ndarray, off: tuple[int, ...], on: tuple[int, ...]) -> np.ndarray:
    """(H, W, 3) uint8: colour ``on`` where the (H, W) bool ``mask`` is set, else ``off``.
    OpenCV's table lookup, outside the GIL and on all cores (a map picture and the frames
    are drawn on threads beside Python work): 3x faster than a palette ``np.take``, 10x a
    masked assignment."""
    if mask.size == 0:
        return np.zeros((*mask.shape, 3), dtype=np.uint8)
    table = np.zeros((256, 1, 3), dtype=np.uint8)
    table[0, 0], table[1, 0] = off, on
    index = mask.view(np.uint8)
    return cv2.LUT(cv2.merge([index, index, index]), table)
