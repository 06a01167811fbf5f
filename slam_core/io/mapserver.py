"""The occupancy map in ROS map_server's format: ``map.pgm`` + ``map.yaml`` (nav2, ROS 1).

map_server reads a pixel's occupancy probability as ``p = (255 - value) / 255`` (with
``negate: 0``); ``p > occupied_thresh`` is occupied, ``p < free_thresh`` free, anything
between unknown (``mode: trinary``). The image's top row is the map's highest y; ``origin``
is the world pose (x, y, yaw) of the lower-left pixel's lower-left corner.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from slam_core.grid import DenseMap

# The values map_saver writes: occupied 0 (p = 1), free 254 (p ~ 0), unknown 205 (p = 0.196).
OCCUPIED, FREE, UNKNOWN = 0, 254, 205
OCCUPIED_THRESH = 0.65
FREE_THRESH = 0.196  # as ROS map_saver writes: 205 (p = 0.19608) stays unknown


def pgm_pixels(log_odds: np.ndarray) -> np.ndarray:
    """(H, W) uint8 pixels, top row = highest y, from (H, W) log-odds with row 0 = lowest y:
    > 0 occupied, < 0 free, 0 unknown (the classes of occupancy.png)."""
    pixels = np.full(log_odds.shape, UNKNOWN, np.uint8)
    pixels[log_odds < 0] = FREE
    pixels[log_odds > 0] = OCCUPIED
    return np.ascontiguousarray(pixels[::-1])


def write_map_server(out_dir: Path, dense: DenseMap, name: str = "map") -> list[Path]:
    """``<name>.pgm`` (binary P5, one pixel per cell) and ``<name>.yaml`` in ``out_dir``."""
    pixels = pgm_pixels(dense.log_odds)
    h, w = pixels.shape
    pgm = out_dir / f"{name}.pgm"
    with pgm.open("wb") as fh:
        comment = f"# slam-service occupancy map, {dense.resolution:g} m/pixel"
        fh.write(f"P5\n{comment}\n{w} {h}\n255\n".encode())
        fh.write(pixels.tobytes())
    yaml = out_dir / f"{name}.yaml"
    ox, oy = (float(v) for v in dense.origin)
    yaml.write_text(
        f"image: {pgm.name}\n"
        "mode: trinary\n"
        f"resolution: {dense.resolution!r}\n"
        f"origin: [{ox!r}, {oy!r}, 0.0]\n"
        "negate: 0\n"
        f"occupied_thresh: {OCCUPIED_THRESH}\n"
        f"free_thresh: {FREE_THRESH}\n"
    )
    return [pgm, yaml]
