"""The render stage's memory-saving forms give the same values as the plain ones: merged
texture tiles in narrow integer types, the texture painted and the point cloud written in
bands of rows."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from slam_core.artifacts import write_points
from slam_core.grid import DenseMap
from slam_core.mapdraw import paint_texture
from slam_core.texture import TextureMap


def _random_map(rng: np.random.Generator, n: int, tile: int = 16) -> TextureMap:
    tex = TextureMap(0.1, tile_cells=tile)
    tex.add(rng.uniform(-20, 20, (n, 2)), rng.integers(0, 256, (n, 3)).astype(np.float64))
    return tex


def test_merged_tiles_are_narrow_and_exact() -> None:
    rng = np.random.default_rng(11)
    parts = [_random_map(rng, 4000) for _ in range(3)]
    whole = TextureMap(0.1, tile_cells=16)
    for part in parts:
        for key in part.counts:  # the plain float64 / int64 sum of the parts
            whole._tile_counts(*key)[:] += part.counts[key].reshape(16, 16)
            whole._tile_sums(*key)[:] += part.sums[key].reshape(16, 16, 3)
    merged = TextureMap(0.1, tile_cells=16)
    for part in parts:
        merged.merge(part)
    assert {a.dtype for a in merged.sums.values()} == {np.dtype(np.uint32)}
    assert {a.dtype for a in merged.counts.values()} == {np.dtype(np.int32)}
    for got, want in zip(merged.mean_image(), whole.mean_image(), strict=True):
        assert np.array_equal(got, want)
    a, b = merged.state_dict(), whole.state_dict()
    assert all(np.array_equal(a[k], b[k]) and a[k].dtype == b[k].dtype for k in a)
    # Points added after a merge widen the tile again and sum as before.
    xy, rgb = np.array([[0.05, 0.05]]), np.array([[200.5, 1.0, 2.0]])
    merged.add(xy, rgb)
    whole.add(xy, rgb)
    a, b = merged.state_dict(), whole.state_dict()
    assert all(np.array_equal(a[k], b[k]) for k in a)


def test_sums_that_do_not_fit_stay_float() -> None:
    tex = TextureMap(0.1, tile_cells=16)
    tex.add(np.array([[0.05, 0.05]]), np.array([[0.5, 1.0, 2.0]]))
    negative = TextureMap(0.1, tile_cells=16)
    negative.add(np.array([[0.05, 0.05]]), np.array([[-1.0, 1.0, 2.0]]))
    for part in (tex, negative):
        merged = TextureMap(0.1, tile_cells=16)
        merged.merge(part)
        assert next(iter(merged.sums.values())).dtype == np.float64
        assert np.array_equal(
            merged.state_dict()["texture_sums"], part.state_dict()["texture_sums"]
        )


def _texture_image(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, tuple[float, float]]:
    tex = _random_map(rng, 20000)
    return tex.mean_image()


def test_texture_painted_in_bands_equals_one_pass() -> None:
    rng = np.random.default_rng(12)
    image, mask, origin = _texture_image(rng)
    where = rng.random((300, 410)) < 0.7
    base = rng.integers(0, 256, (300, 410, 3), dtype=np.uint8)
    one, banded = base.copy(), base.copy()
    map_origin = np.array([-25.0, -22.0])
    paint_texture(one, map_origin, 0.13, image, mask, origin, 0.1, where=where)
    paint_texture(banded, map_origin, 0.13, image, mask, origin, 0.1, where, band_pixels=1000)
    assert not np.array_equal(one, base)  # the texture was painted
    assert np.array_equal(one, banded)


def test_points_written_in_bands_equal_one_pass(tmp_path: Path) -> None:
    rng = np.random.default_rng(13)
    image, mask, origin = _texture_image(rng)
    log_odds = rng.normal(0, 1, (120, 90)).astype(np.float32)
    dense = DenseMap(log_odds, np.array([-30.0, -10.0]), 0.2, -150, -50)
    texture = (image, mask, origin, 0.1)
    one = write_points(tmp_path / "one.ply", dense, texture)
    banded = write_points(tmp_path / "banded.ply", dense, texture, band_cells=500)
    assert mask.shape[0] > 500 // mask.shape[1] + 1  # several bands
    assert one.read_bytes() == banded.read_bytes()
    assert int((log_odds > 0).sum() + mask.sum()) == int(
        one.read_bytes().split(b"element vertex ")[1].split(b"\n")[0]
    )
