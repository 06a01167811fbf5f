"""The texture stage of a run: every stereo pair of the dataset, placed with the SLAM pose
at its stamp, accumulated into a :class:`TextureMap`; the artefacts and the metrics.

Resumable like the engine: ``TextureBuilder.run(max_pairs)`` processes the next pairs and
``state_dict`` / ``from_state_dict`` carry everything, so a worker can checkpoint between
chunks of pairs.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from slam_core.calibration import Calibration
from slam_core.errors import DatasetError, SlamError
from slam_core.io.png import read_gray8
from slam_core.io.truth_texture import TRUTH_TEXTURE_META, read_truth_texture
from slam_core.texture import (
    RoadView,
    StereoRig,
    TextureMap,
    TextureParams,
    decode_bayer,
    needs_rectification,
)
from slam_core.trajectory import Trajectory


def stereo_rig(calibration: Calibration) -> StereoRig | None:
    """The rig of a dataset, or None when its stereo calibration is absent."""
    c = calibration
    if not (c.left_camera and c.right_camera and c.stereo_baseline_m and c.vehicle_to_stereo):
        return None
    return StereoRig.from_calibration(
        c.left_camera, c.right_camera, c.stereo_baseline_m, c.vehicle_to_stereo
    )


def read_raw(path: Path) -> np.ndarray:
    """A one-channel 8-bit Bayer image, or a DatasetError naming the file."""
    raw = read_gray8(path)
    if raw.ndim != 2 or raw.dtype != np.uint8:
        raise DatasetError(
            f"expected a one-channel 8-bit Bayer image, got shape {raw.shape} {raw.dtype}",
            file=path,
        )
    return raw


def _read_ahead(
    reader: ThreadPoolExecutor, pair: tuple[int, Path, Path]
) -> tuple[Future[np.ndarray], Future[np.ndarray]]:
    """A pair's two images, read at once on the reader's two threads (libdeflate and the
    unfilter release the GIL): the first pair of a call has nothing else to overlap."""
    return reader.submit(read_raw, pair[1]), reader.submit(read_raw, pair[2])


def _read_pair(
    ahead: tuple[Future[np.ndarray], Future[np.ndarray]],
) -> tuple[np.ndarray, np.ndarray] | DatasetError:
    """A pair's raw Bayer images, or the error naming the bad one (the left first)."""
    try:
        return ahead[0].result(), ahead[1].result()
    except DatasetError as exc:
        return exc


class TextureBuilder:
    """Accumulates the texture of ``pairs`` ((t_ns, left, right) paths) along ``trajectory``.

    ``run`` goes through the pairs in order from ``done``; a builder started at ``start``
    covers a part of them (a worker's share), and parts combine with ``merge``: the sums
    are of integer colours, so any split and any order give the same bytes.
    """

    def __init__(
        self,
        pairs: list[tuple[int, Path, Path]],
        rig: StereoRig,
        trajectory: Trajectory,
        params: TextureParams,
        start: int = 0,
    ) -> None:
        t0, t1 = trajectory.t_ns[0], trajectory.t_ns[-1]
        # Pairs outside the trajectory's time span have no pose to place them with.
        self.pairs = [p for p in pairs[:: params.image_stride] if t0 <= p[0] <= t1]
        self.rig, self.trajectory, self.params = rig, trajectory, params
        self.texture = TextureMap(params.resolution)
        self.done = start
        self.processed = 0
        self.rectify: bool | None = params.rectify
        self.seconds = 0.0
        self.points = 0
        self.skipped: list[str] = []
        self._view: RoadView | None = None

    @property
    def total(self) -> int:
        return len(self.pairs)

    def resolve_rectify(self) -> bool:
        """Whether the pairs need rectifying: the setting, else decided from the first pair
        (the same for every part of a job, so the parts agree)."""
        if self.rectify is None:
            self.rectify = False
            for _, left_path, right_path in self.pairs:
                try:
                    left, right = read_raw(left_path), read_raw(right_path)
                except DatasetError:
                    continue
                self.rectify = needs_rectification(
                    self.rig, decode_bayer(left), decode_bayer(right)
                )
                break
        return self.rectify

    def view(self) -> RoadView:
        """The rig's road view for these settings, built on first use."""
        if self._view is None:
            self._view = RoadView.build(self.rig, self.params, self.resolve_rectify())
        return self._view

    def use_view(self, view: RoadView) -> None:
        """Share a view built before for the same rig and settings (it costs a ray table)."""
        if view.params != self.params or view.rectified != self.resolve_rectify():
            raise SlamError("the road view was built for other texture settings")
        self._view = view

    def run(
        self, max_pairs: int | None = None, progress: Callable[[int], None] | None = None
    ) -> int:
        """Process the next ``max_pairs`` pairs (None: all left); returns how many.

        Three steps overlap, each on its own threads, as libdeflate, OpenCV and the compiled
        kernels release the GIL: the next pair is read (its PNGs decoded: the largest part
        of what the stage adds to its matcher) while this one is made ready (demosaiced,
        rectified) and matched, and the one before is placed into texture cells and added to
        the texture (in pair order: the placer is one thread). The OpenCV steps stay on
        this thread: OpenCV runs one parallel loop at a time in a process (a second one runs
        alone on its caller's thread), so an SGBM call that met the reader's remap matched
        on one thread (bench/RESULTS.md, session 8)."""
        end = self.total if max_pairs is None else min(self.total, self.done + max_pairs)
        start = self.done
        view = self.view()
        todo = self.pairs[start:end]
        with ThreadPoolExecutor(2) as reader, ThreadPoolExecutor(1) as placer:
            ahead = _read_ahead(reader, todo[0]) if todo else None
            placing: Future[int] | None = None
            for k, (t_ns, _, _) in enumerate(todo):
                began = time.perf_counter()
                assert ahead is not None
                pair = _read_pair(ahead)
                if k + 1 < len(todo):
                    ahead = _read_ahead(reader, todo[k + 1])
                previous, placing = placing, None
                if isinstance(pair, DatasetError):  # one bad image must not sink the run
                    self.skipped.append(str(pair))
                elif not view.empty:
                    bgr, gray_left, gray_right = view.prepare(pair[0], pair[1], self.rig)
                    disp16 = view.matcher().compute(gray_left, gray_right)
                    placing = placer.submit(self._place, view, bgr, disp16, t_ns)
                if k > 0:
                    self._finish_pair(previous, progress)
                self.seconds += time.perf_counter() - began
            began = time.perf_counter()
            if todo:
                self._finish_pair(placing, progress)
            self.seconds += time.perf_counter() - began
        return end - start

    def _place(self, view: RoadView, bgr: np.ndarray, disp16: np.ndarray, t_ns: int) -> int:
        """Add a matched pair's road cells to the texture; returns its road points."""
        pose = self.trajectory.interpolate(np.array([t_ns], dtype=np.int64))[0]
        window = view.cell_window(disp16, bgr, pose)
        if not window.counts.size:
            return 0
        self.texture.add_window(window)
        return window.points

    def _finish_pair(
        self, placing: Future[int] | None, progress: Callable[[int], None] | None
    ) -> None:
        """Count a pair once it is placed (None: it was skipped or sees no road)."""
        if placing is not None:
            self.points += placing.result()
        self.done += 1
        self.processed += 1
        if progress is not None:
            progress(1)

    def merge(self, part: TextureBuilder) -> None:
        """Add a part's texture and counters (parts are merged in their order)."""
        self.texture.merge(part.texture)
        self.processed += part.processed
        self.done = max(self.done, part.done)
        self.seconds += part.seconds
        self.points += part.points
        self.skipped += part.skipped
        if self.rectify is None:
            self.rectify = part.rectify

    def stats(self) -> dict[str, Any]:
        return {
            "pairs": self.total,
            "pairs_done": self.processed,
            "rectified": self.rectify,
            "road_points": self.points,
            "cells_covered": self.texture.cells_covered(),
            "resolution_m": self.params.resolution,
            "seconds": round(self.seconds, 3),
            "seconds_per_pair": round(self.seconds / self.processed, 4) if self.processed else None,
            "skipped": self.skipped,
        }

    def state_dict(self) -> dict[str, np.ndarray]:
        state = self.texture.state_dict()
        state.update(
            texture_done=np.array(self.done),
            texture_processed=np.array(self.processed),
            texture_rectify=np.array(-1 if self.rectify is None else int(self.rectify)),
            texture_seconds=np.array(self.seconds),
            texture_points=np.array(self.points),
            texture_skipped=np.array(json.dumps(self.skipped)),
        )
        return state

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        self.texture = TextureMap.from_state_dict(state)
        self.done = int(state["texture_done"])
        self.processed = int(state["texture_processed"])
        rect = int(state["texture_rectify"])
        self.rectify = None if rect < 0 else bool(rect)
        self.seconds = float(state["texture_seconds"])
        self.points = int(state["texture_points"])
        self.skipped = list(json.loads(str(state["texture_skipped"])))
        self._view = None


def write_texture(
    out_dir: Path,
    image: np.ndarray,
    mask: np.ndarray,
    origin: tuple[float, float],
    resolution: float,
) -> list[Path]:
    """texture.png (north up, uncovered cells transparent), texture.npy and texture.json
    from :meth:`TextureMap.mean_image`'s (H, W, 3) uint8 RGB, (H, W) mask and origin (m)."""
    if image.size == 0:
        raise SlamError("the texture map is empty: no road points were found")
    npy = out_dir / "texture.npy"
    np.save(npy, image)
    # BGRA filled in place: a stack of the channels would copy the picture twice more.
    rgba = np.empty((*mask.shape, 4), np.uint8)
    rgba[:, :, :3] = image[:, :, ::-1]
    rgba[:, :, 3] = mask
    rgba[:, :, 3] *= 255
    png = out_dir / "texture.png"
    cv2.imwrite(str(png), rgba)
    meta = {
        "origin": list(origin),
        "resolution": resolution,
        "shape": list(image.shape),
        "indexing": "image[row, col], row 0 = north (largest y); cell lower-left corner = "
        "(origin_x + col * res, origin_y + (rows - 1 - row) * res)",
        "cells_covered": int(mask.sum()),
    }
    js = out_dir / "texture.json"
    js.write_text(json.dumps(meta, indent=2))
    return [npy, png, js]


def texture_metrics(
    texture: TextureMap, dataset_root: Path, path_xy: np.ndarray, radius_m: float = 20.0
) -> dict[str, Any] | None:
    """Colour error and coverage against the generator's true ground colour, if present.

    Coverage: the share of road cells within ``radius_m`` of the path that got colour.
    Colour error: mean absolute RGB difference (0-255) over the covered road cells.
    """
    if not (dataset_root / TRUTH_TEXTURE_META).is_file():
        return None
    _, truth = read_truth_texture(dataset_root)
    res, height = truth.resolution_m, truth.road.shape[0]
    road_rows = np.flatnonzero(truth.road.any(axis=1))
    road_cols = np.flatnonzero(truth.road.any(axis=0))
    result: dict[str, Any] = {"road_cells_near_path": 0, "coverage": 0.0, "radius_m": radius_m,
                              "truth_resolution_m": res}  # fmt: skip
    if road_rows.size == 0:
        return result

    # Row 0 is north: cell (r, c) is world cell (i0 + c, j0 + H - 1 - r). The road cells'
    # centres span [lo, hi]; they are taken by bands of rows (a city's truth has tens of
    # millions of cells, whose coordinates and samples at once took a GB), in row order.
    def centres_of(rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        return np.column_stack(
            [(truth.i0 + cols + 0.5) * res, (truth.j0 + height - 1 - rows + 0.5) * res]
        )

    box = centres_of(road_rows[[-1, 0]], road_cols[[0, -1]])
    near_path = _PathDistance(box[0], box[1], path_xy, radius_m)
    near_count, covered_count, diffs = 0, 0, [np.zeros((0, 3))]
    band = max(1, (1 << 20) // max(truth.road.shape[1], 1))
    for r0 in range(int(road_rows[0]), int(road_rows[-1]) + 1, band):
        rows, cols = np.nonzero(truth.road[r0 : r0 + band])
        rows += r0
        centres = centres_of(rows, cols)
        near = near_path.within(centres)
        centres, rows, cols = centres[near], rows[near], cols[near]
        sampled, covered = _sample_texture(texture, centres)
        near_count += centres.shape[0]
        covered_count += int(covered.sum())
        truth_rgb = truth.rgb[rows[covered], cols[covered]].astype(float)
        diffs.append(np.abs(sampled[covered] - truth_rgb))
    result["road_cells_near_path"] = near_count
    result["coverage"] = covered_count / near_count if near_count else 0.0
    if covered_count:
        diff = np.concatenate(diffs)
        result["colour_mae"] = float(diff.mean())
        result["colour_mae_per_channel"] = [float(v) for v in diff.mean(axis=0)]
    return result


class _PathDistance:
    """Whether points lie within ``radius`` m of the (M, 2) path, to about ``cell`` m, for
    points inside the box [lo, hi] (m).

    The path is drawn into a raster of ``cell``-metre cells over the box and the path (plus
    the radius) and a Euclidean distance transform gives every cell its distance to it.
    """

    def __init__(
        self, lo: np.ndarray, hi: np.ndarray, path_xy: np.ndarray, radius: float, cell: float = 0.5
    ) -> None:
        self.lo = np.minimum(lo, path_xy.min(axis=0)) - radius - cell
        top = np.maximum(hi, path_xy.max(axis=0)) + radius + cell
        shape = (
            int(np.ceil((top[1] - self.lo[1]) / cell)) + 1,
            int(np.ceil((top[0] - self.lo[0]) / cell)) + 1,
        )
        free = np.full(shape, 255, np.uint8)
        px = np.round((path_xy - self.lo) / cell).astype(np.int32)
        cv2.polylines(free, [px.reshape(-1, 1, 2)], False, 0, 1)
        self.distance = cv2.distanceTransform(free, cv2.DIST_L2, cv2.DIST_MASK_PRECISE) * cell
        self.radius, self.cell = radius, cell

    def within(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool for (N, 2) points (m) in the box."""
        cols, rows = np.round((points - self.lo) / self.cell).astype(np.int64).T
        return self.distance[rows, cols] <= self.radius


def _sample_texture(texture: TextureMap, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) mean colour and (N,) covered mask of the texture cells under world points."""
    cells = np.floor(xy / texture.resolution).astype(np.int64)
    tiles = np.floor_divide(cells, texture.tile)
    local = cells - tiles * texture.tile
    out = np.zeros((xy.shape[0], 3))
    covered = np.zeros(xy.shape[0], bool)
    flat = tiles[:, 0] * (1 << 32) + tiles[:, 1]
    order = np.argsort(flat, kind="stable")
    for chunk in np.split(order, np.flatnonzero(np.diff(flat[order])) + 1):
        if chunk.size == 0:
            continue
        key = (int(tiles[chunk[0], 0]), int(tiles[chunk[0], 1]))
        if key not in texture.sums:
            continue
        idx = local[chunk, 0] * texture.tile + local[chunk, 1]
        n = texture.counts[key][idx]
        ok = n > 0
        out[chunk[ok]] = texture.sums[key][idx[ok]] / n[ok, None]
        covered[chunk[ok]] = True
    return out, covered
