"""Frames of a run (map, path, particles, optionally texture) and the video made from them.

Frames are rendered straight from the grid's tiles at a coarser cell size (each tile
shrunk by a compiled max/min block reduction that keeps walls visible), so a frame costs in
proportion to the tiles seen, never a dense copy of the whole map at full resolution.
The video is H.264 in an MP4 (yuv420p, +faststart, so browsers play it while it loads),
encoded by the ffmpeg that the imageio-ffmpeg wheel ships; the preview is an animated WebP.
"""

from __future__ import annotations

import contextlib
import subprocess
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import imageio_ffmpeg
import numpy as np
from numba import njit

from slam_core.errors import SlamError
from slam_core.grid import TiledGrid
from slam_core.mapdraw import (
    COLOURS,
    annotate,
    paint_texture,
    thicken_walls,
    two_colours,
    wall_thickness,
)

PARTICLE_COLOUR = (60, 220, 60)


def coarse_map(grid: TiledGrid, factor: int) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) float32 log-odds at ``factor`` x the grid's cell size over the allocated
    tiles' bounding box (row 0 = lowest y), and the world (x, y) of its lower-left corner.

    A block is occupied if any cell is, else free if any cell is free.
    """
    ts = grid.tile_size
    if ts % factor:
        raise SlamError(f"frame scale factor {factor} must divide the tile size {ts}")
    rows, cols = np.nonzero(grid.table >= 0)
    if rows.size == 0:
        return np.zeros((0, 0), np.float32), np.zeros(2)
    k = ts // factor
    r0, c0 = rows.min(), cols.min()
    out = np.zeros(((rows.max() - r0 + 1) * k, (cols.max() - c0 + 1) * k), np.float32)
    _coarse_blocks(grid.pool, grid.table, factor, int(r0), int(c0), out)
    origin = np.array([(grid.tx0 + c0) * ts, (grid.ty0 + r0) * ts], float) * grid.resolution
    return out, origin


@njit(cache=True, nogil=True)
def _coarse_blocks(
    pool: np.ndarray, table: np.ndarray, factor: int, r0: int, c0: int, out: np.ndarray
) -> None:
    """Each allocated tile's ``factor`` x ``factor`` blocks into ``out``: the block's largest
    log-odds if positive, else its smallest. One pass over the tiles, no copy of the pool
    (numpy's reduction over a 5-D view of the pool was most of a frame's time)."""
    k = pool.shape[1] // factor
    for r in range(table.shape[0]):
        for c in range(table.shape[1]):
            t = table[r, c]
            if t < 0:
                continue
            for a in range(k):
                for b in range(k):
                    hi = -np.inf
                    lo = np.inf
                    for y in range(a * factor, (a + 1) * factor):
                        for x in range(b * factor, (b + 1) * factor):
                            v = pool[t, y, x]
                            hi = max(hi, v)
                            lo = min(lo, v)
                    out[(r - r0) * k + a, (c - c0) * k + b] = hi if hi > 0 else lo


@dataclass(frozen=True)
class FrameView:
    """What a frame needs of the map, taken at its scan: (H, W) float32 coarse log-odds
    (row 0 = lowest y), the world (x, y) of its lower-left corner (m) and its cell size (m).
    Drawing from it needs no grid, so a frame can be drawn while the engine moves on."""

    log_odds: np.ndarray
    origin: np.ndarray
    cell: float


def frame_view(grid: TiledGrid, max_side: int = 1024) -> FrameView:
    """The grid's seen part (allocated tiles, not the table's growth slack) at the
    smallest power-of-two reduction that fits ``max_side`` pixels."""
    rows, cols = np.nonzero(grid.table >= 0)
    span = (max(np.ptp(rows), np.ptp(cols)) + 1) * grid.tile_size if rows.size else 1
    factor = 1
    while span / factor > max_side and factor < grid.tile_size:
        factor *= 2
    lo, origin = coarse_map(grid, factor)
    return FrameView(lo, origin, grid.resolution * factor)


def render_frame(
    grid: TiledGrid,
    path_xy: np.ndarray,
    particles: np.ndarray | None = None,
    max_side: int = 1024,
    texture: tuple[np.ndarray, np.ndarray, tuple[float, float], float] | None = None,
    caption: str = "",
) -> np.ndarray:
    """(H, W, 3) uint8 RGB frame, north up, the map at most ``max_side`` pixels on a side,
    with a strip below it: a scale bar and ``caption`` (e.g. :func:`frame_caption`).

    ``path_xy``: (N, 2) world path in metres; ``particles``: (P, 3) poses to dot;
    ``texture``: (RGB image north up, coverage mask, lower-left world corner, cell size)
    painted under free cells where it has colour.
    """
    return draw_frame(frame_view(grid, max_side), path_xy, particles, texture, caption)


def draw_frame(
    view: FrameView,
    path_xy: np.ndarray,
    particles: np.ndarray | None = None,
    texture: tuple[np.ndarray, np.ndarray, tuple[float, float], float] | None = None,
    caption: str = "",
) -> np.ndarray:
    """:func:`render_frame` from a :class:`FrameView` (same arguments otherwise)."""
    lo, origin, cell = view.log_odds, view.origin, view.cell
    img = two_colours(lo < 0, COLOURS["unknown"], COLOURS["free"])
    if texture is not None and lo.size:
        paint_texture(img, origin, cell, *texture)
    img = img[::-1].copy()  # north up
    # Walls at least 2 px: one-cell walls would vanish when the video scales the frame down.
    img[thicken_walls((lo > 0)[::-1], wall_thickness(max(img.shape[:2])))] = COLOURS["occupied"]

    def to_px(xy: np.ndarray) -> np.ndarray:
        col = (xy[:, 0] - origin[0]) / cell
        row = lo.shape[0] - (xy[:, 1] - origin[1]) / cell
        return np.stack([col, row], axis=1).round().astype(np.int32)

    if len(path_xy) >= 2 and img.size:
        cv2.polylines(
            img, [to_px(path_xy).reshape(-1, 1, 2)], False, COLOURS["path"], 2, lineType=cv2.LINE_AA
        )
    if particles is not None and img.size:
        for x, y in to_px(particles[:, :2]):
            cv2.circle(img, (int(x), int(y)), 1, PARTICLE_COLOUR, -1)
    return annotate(img, cell, caption, legend=False)


def frame_caption(elapsed_s: float, scans_done: int, scans_total: int) -> str:
    """``t 12.3 s  scan 500 / 3000``: seconds since the first scan, scans processed of all."""
    return f"t {elapsed_s:.1f} s  scan {scans_done} / {scans_total}"


def write_png(path: Path, rgb: np.ndarray) -> None:
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise SlamError(f"could not write {path}")


def _ffmpeg() -> str:
    return str(imageio_ffmpeg.get_ffmpeg_exe())


def _letterbox(rgb: np.ndarray, width: int, height: int) -> np.ndarray:
    """Scale ``rgb`` to fit (width, height) keeping its aspect; pad with the unknown colour."""
    canvas = np.empty((height, width, 3), np.uint8)
    canvas[:] = COLOURS["unknown"]
    if rgb.size == 0:
        return canvas
    scale = min(width / rgb.shape[1], height / rgb.shape[0])
    w, h = max(1, int(rgb.shape[1] * scale)), max(1, int(rgb.shape[0] * scale))
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_NEAREST
    small = cv2.resize(rgb, (w, h), interpolation=interp)
    y0, x0 = (height - h) // 2, (width - w) // 2
    canvas[y0 : y0 + h, x0 : x0 + w] = small
    return canvas


MP4_SIZE, PREVIEW_SIZE = (1280, 720), (480, 270)
MP4_ARGS = ["-c:v", "libx264", "-preset", "veryfast", "-crf", "23", "-pix_fmt", "yuv420p",
            "-movflags", "+faststart"]  # fmt: skip
PREVIEW_ARGS = ["-c:v", "libwebp_anim", "-loop", "0", "-quality", "70", "-an"]
PREVIEW_FPS, PREVIEW_FRAMES = 8.0, 60


class _Encoder:
    """An ffmpeg process encoding raw RGB frames of ``size``, letterboxed, into ``out``.
    Its messages go to a file: a pipe left unread could fill while frames are written to
    another encoder."""

    def __init__(self, out: Path, size: tuple[int, int], fps: float, codec_args: list[str]):
        width, height = size
        raw = ["-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{width}x{height}", "-r", f"{fps:g}"]
        cmd = [_ffmpeg(), "-y", "-loglevel", "error", *raw, "-i", "-", *codec_args, str(out)]
        self.out, self.size = out, size
        self._log = tempfile.TemporaryFile()  # noqa: SIM115  (closed by close())
        self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stderr=self._log)

    def add(self, rgb: np.ndarray) -> None:
        assert self._proc.stdin is not None
        self._proc.stdin.write(_letterbox(rgb, *self.size).tobytes())

    def close(self) -> Path:
        """Wait for the file; a SlamError with ffmpeg's message if it failed."""
        if self._proc.stdin is not None:
            # A broken pipe means ffmpeg ended early; its code and message say why.
            with contextlib.suppress(BrokenPipeError):
                self._proc.stdin.close()
        code = self._proc.wait()
        self._log.seek(0)
        err = self._log.read().decode(errors="replace")
        self._log.close()
        if code != 0:
            raise SlamError(f"ffmpeg failed writing {self.out.name}: {err.strip()[:500]}")
        return self.out


def _read_frame(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise SlamError(f"cannot read frame {path}")
    return bgr[:, :, ::-1]


def _encode_all(frames: Sequence[Path], encoders: list[tuple[_Encoder, set[int] | None]]) -> None:
    """Each frame decoded once and given to every encoder whose picks (None: all) hold its
    index; the encoders (separate processes) run side by side."""
    try:
        for i, frame in enumerate(frames):
            rgb = _read_frame(frame)
            for encoder, picks in encoders:
                if picks is None or i in picks:
                    encoder.add(rgb)
    finally:
        # Every encoder is closed even when one failed; the first failure is raised.
        errors: list[SlamError] = []
        for encoder, _ in encoders:
            try:
                encoder.close()
            except SlamError as exc:
                errors.append(exc)
        if errors:
            raise errors[0]


def preview_picks(n_frames: int, max_frames: int = PREVIEW_FRAMES) -> list[int]:
    """The evenly spread frame indices the preview shows."""
    return [
        int(i)
        for i in np.unique(np.linspace(0, n_frames - 1, min(max_frames, n_frames)).astype(int))
    ]


def write_video(
    frames: Sequence[Path], out: Path, fps: float = 20.0, size: tuple[int, int] = MP4_SIZE
) -> Path:
    """H.264 MP4 of the frame PNGs, letterboxed to ``size`` (even sides, browser-safe)."""
    if not frames:
        raise SlamError("no frames to make a video from")
    _encode_all(frames, [(_Encoder(out, size, fps, MP4_ARGS), None)])
    return out


def write_preview(
    frames: Sequence[Path],
    out: Path,
    max_frames: int = PREVIEW_FRAMES,
    fps: float = PREVIEW_FPS,
    size: tuple[int, int] = PREVIEW_SIZE,
) -> Path:
    """A small looping animated WebP of at most ``max_frames`` evenly picked frames."""
    if not frames:
        raise SlamError("no frames to make a preview from")
    picks = preview_picks(len(frames), max_frames)
    _encode_all([frames[i] for i in picks], [(_Encoder(out, size, fps, PREVIEW_ARGS), None)])
    return out


def write_video_and_preview(
    frames: Sequence[Path], mp4: Path, webp: Path, fps: float = 20.0
) -> list[Path]:
    """:func:`write_video` and :func:`write_preview` (default sizes) in one pass over the
    frames, the same bytes: each PNG is decoded once and both encoders run at once."""
    if not frames:
        raise SlamError("no frames to make a video from")
    encoders = [
        (_Encoder(mp4, MP4_SIZE, fps, MP4_ARGS), None),
        (_Encoder(webp, PREVIEW_SIZE, PREVIEW_FPS, PREVIEW_ARGS), set(preview_picks(len(frames)))),
    ]
    _encode_all(frames, encoders)
    return [mp4, webp]


class VideoStream:
    """slam.mp4 and preview.webp encoded while the frames are drawn, the same bytes as
    :func:`write_video_and_preview` on the written frames: ``n_frames`` (the schedule's
    count, known before the run) places the preview's picks. Frames come in order."""

    def __init__(self, mp4: Path, webp: Path, n_frames: int, fps: float = 20.0) -> None:
        if n_frames < 1:
            raise SlamError("no frames to make a video from")
        self.paths = [mp4, webp]
        self.n_frames, self.added = n_frames, 0
        self.seconds = 0.0
        self._picks = set(preview_picks(n_frames))
        self._mp4 = _Encoder(mp4, MP4_SIZE, fps, MP4_ARGS)
        self._webp = _Encoder(webp, PREVIEW_SIZE, PREVIEW_FPS, PREVIEW_ARGS)

    def add(self, rgb: np.ndarray) -> None:
        """The next frame, (H, W, 3) uint8 RGB as written to its PNG."""
        began = time.perf_counter()
        self._mp4.add(rgb)
        if self.added in self._picks:
            self._webp.add(rgb)
        self.added += 1
        self.seconds += time.perf_counter() - began

    def close(self) -> list[Path]:
        """Wait for both files; a SlamError if an encoder failed or frames are missing."""
        began = time.perf_counter()
        errors = []
        for encoder in (self._mp4, self._webp):
            try:
                encoder.close()
            except SlamError as exc:
                errors.append(exc)
        self.seconds += time.perf_counter() - began
        if errors:
            raise errors[0]
        if self.added != self.n_frames:
            raise SlamError(f"the video got {self.added} frames of {self.n_frames}")
        return self.paths
