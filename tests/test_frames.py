from __future__ import annotations

import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from slam_core.artifacts import COLOURS
from slam_core.config import RunParams
from slam_core.engine import SlamEngine
from slam_core.errors import SlamError
from slam_core.frames import (
    VideoStream,
    _ffmpeg,
    coarse_map,
    preview_picks,
    render_frame,
    write_png,
    write_preview,
    write_video,
    write_video_and_preview,
)
from slam_core.grid import TiledGrid
from slam_core.io.dataset import open_dataset
from slam_core.pipeline import prepare_inputs
from slam_core.products import frames_ahead, run_with_frames


def _grid_with_wall() -> TiledGrid:
    grid = TiledGrid(0.5, tile_size=16)
    grid.reserve(-10, -10, 10, 10)
    for ix in range(-20, 20):
        for iy in range(-20, 20):
            tx, ty = (ix >> grid.shift) - grid.tx0, (iy >> grid.shift) - grid.ty0
            if grid.table[ty, tx] < 0:
                grid.table[ty, tx] = grid.n_tiles
                grid.n_tiles_arr[0] += 1
            value = 3.0 if ix == 10 else -1.0
            grid.pool[grid.table[ty, tx], iy & 15, ix & 15] = value
    return grid


def test_coarse_map_keeps_walls() -> None:
    grid = _grid_with_wall()
    fine, _ = coarse_map(grid, 1)
    small, origin = coarse_map(grid, 4)
    assert small.shape == (fine.shape[0] // 4, fine.shape[1] // 4)
    # The one-cell-thick wall survives a 4x reduction in every row block it crosses.
    wall_col = (10 * 0.5 - origin[0]) // 2.0
    assert (small[:, int(wall_col)] > 0).sum() == 40 // 4
    assert (small < 0).sum() > 0


def test_frame_colours_path_and_particles() -> None:
    grid = _grid_with_wall()
    path = np.array([[-5.0, 0.0], [0.0, 0.0]])
    img = render_frame(grid, path, particles=np.array([[2.0, 2.0, 0.0]]))
    colours = {tuple(c) for c in img.reshape(-1, 3)}
    assert tuple(COLOURS["occupied"]) in colours and tuple(COLOURS["free"]) in colours
    assert any(c[0] > 150 and c[1] < 120 for c in colours)  # red path
    assert any(c[1] > 150 and c[0] < 120 for c in colours)  # green particle


def test_video_is_h264_and_preview_is_animated_webp(tmp_path: Path) -> None:
    grid = _grid_with_wall()
    frames = []
    for k in range(12):
        p = tmp_path / f"frame_{k:05d}.png"
        write_png(p, render_frame(grid, np.array([[-5.0, 0.0], [-5.0 + k, 0.0]])))
        frames.append(p)
    mp4 = write_video(frames, tmp_path / "slam.mp4", fps=10)
    probe = subprocess.run(
        [_ffmpeg(), "-hide_banner", "-i", str(mp4)], capture_output=True, text=True
    ).stderr
    assert "Video: h264" in probe and "yuv420p" in probe and "1280x720" in probe
    assert mp4.read_bytes()[4:8] == b"ftyp"
    webp = write_preview(frames, tmp_path / "preview.webp")
    data = webp.read_bytes()
    assert data[:4] == b"RIFF" and data[8:12] == b"WEBP" and b"ANIM" in data[:100]


def test_coarse_map_is_the_block_max_or_min_of_every_tile() -> None:
    """The compiled reduction against numpy on a map of random log-odds in scattered tiles."""
    rng = np.random.default_rng(2)
    grid = TiledGrid(0.2, tile_size=16)
    grid.reserve(-30, -30, 30, 30)
    h, w = grid.table.shape
    for ty, tx in zip(rng.integers(0, h, 40), rng.integers(0, w, 40), strict=True):
        if grid.table[ty, tx] < 0:
            grid.table[ty, tx] = grid.n_tiles
            grid.pool[grid.n_tiles] = rng.choice([-2.0, -0.5, 0.0, 0.7, 3.0], (16, 16))
            grid.n_tiles_arr[0] += 1
    rows, cols = np.nonzero(grid.table >= 0)
    for factor in (1, 2, 4, 16):
        k = 16 // factor
        blocks = grid.pool[grid.table[rows, cols]].reshape(-1, k, factor, k, factor)
        hi, lo = blocks.max(axis=(2, 4)), blocks.min(axis=(2, 4))
        want = np.zeros(((np.ptp(rows) + 1) * k, (np.ptp(cols) + 1) * k), np.float32)
        small = np.where(hi > 0, hi, lo)
        for tile, r, c in zip(small, rows - rows.min(), cols - cols.min(), strict=True):
            want[r * k : (r + 1) * k, c * k : (c + 1) * k] = tile
        got, origin = coarse_map(grid, factor)
        assert np.array_equal(got, want)
        corner = np.array([grid.tx0 + cols.min(), grid.ty0 + rows.min()]) * 16 * 0.2
        assert np.allclose(origin, corner)


def _frames(folder: Path, n: int) -> list[Path]:
    grid = _grid_with_wall()
    paths = []
    for k in range(n):
        p = folder / f"frame_{k:06d}.png"
        write_png(p, render_frame(grid, np.array([[-5.0, 0.0], [-5.0 + k % 10, k / n]])))
        paths.append(p)
    return paths


def test_video_streamed_or_from_files_gives_the_same_bytes(tmp_path: Path) -> None:
    """One pass with both encoders side by side, and frames fed while drawn, against each
    file made on its own; 65 frames, so the preview picks 60 of them."""
    frames = _frames(tmp_path, 65)
    alone = [
        write_video(frames, tmp_path / "alone.mp4", fps=20),
        write_preview(frames, tmp_path / "alone.webp"),
    ]
    both = write_video_and_preview(frames, tmp_path / "both.mp4", tmp_path / "both.webp", 20)
    stream = VideoStream(tmp_path / "stream.mp4", tmp_path / "stream.webp", len(frames), 20)
    for p in frames:
        stream.add(cv2.imread(str(p))[:, :, ::-1])
    streamed = stream.close()
    assert len(preview_picks(65)) == 60
    for made in (both, streamed):
        assert [p.read_bytes() for p in made] == [p.read_bytes() for p in alone]


def test_video_stream_counts_its_frames(tmp_path: Path) -> None:
    frames = _frames(tmp_path, 3)
    stream = VideoStream(tmp_path / "s.mp4", tmp_path / "s.webp", 4)
    for p in frames:
        stream.add(cv2.imread(str(p))[:, :, ::-1])
    with pytest.raises(SlamError, match="3 frames of 4"):
        stream.close()


def test_frames_ahead_is_what_run_with_frames_writes(small_dataset: Path, tmp_path: Path) -> None:
    """The schedule's count, for a whole run and for runs resumed at and between marks."""
    dataset = open_dataset(small_dataset)
    for every, chunks in ((50, [None]), (100, [150, 100, None]), (64, [64, 1, None])):
        params = RunParams(particles=5, frame_every=every, texture={"enabled": False})
        engine = SlamEngine(prepare_inputs(dataset, params), params)
        folder = tmp_path / f"frames{every}"
        for chunk in chunks:
            ahead = frames_ahead(engine, every)
            before = len(list(folder.glob("frame_*.png"))) if folder.is_dir() else 0
            run_with_frames(engine, chunk, folder, every, 256)
            assert len(list(folder.glob("frame_*.png"))) - before == ahead - frames_ahead(
                engine, every
            )
        assert frames_ahead(engine, every) == 0
        assert len(list(folder.glob("frame_*.png"))) == -(-engine.n_scans // every)
