"""Write a complete synthetic drive in the dataset layout (DATASET.md), with its truth.

``generate_drive`` builds a city, drives the car through it, simulates the sensors and
writes ``sensor_data/``, ``param/``, ``ground_truth.tum`` and ``synth.json``. All
randomness comes from one seed, split into independent streams per concern, so e.g.
changing the lidar noise does not move the buildings.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from slam_core.calibration import Calibration
from slam_core.errors import ParameterError
from slam_core.io.csvwrite import write_csv_rows
from slam_core.io.paramwrite import write_param_dir
from slam_core.io.truth_texture import TRUTH_ROAD_MASK, TRUTH_TEXTURE, TRUTH_TEXTURE_META
from slam_core.io.tum import write_tum
from slam_core.synth.config import SynthConfig
from slam_core.synth.groundtex import truth_texture
from slam_core.synth.raycast import BoxGrid, beam_directions, build_grid, cast_scans
from slam_core.synth.route import Drive, plan_drive
from slam_core.synth.sensors import (
    TrueSensorParams,
    clock,
    encoder_counts,
    fog_increments,
    noisy_ranges,
    signed_uniform,
)
from slam_core.synth.stereo import SceneLook, bayer_bg, draw_look, render_pair, stereo_rays
from slam_core.synth.world import BUILDING, PARKED_CAR, POLE, TREE, City
from slam_core.synth.worlds import build_world
from slam_core.synth.worldstats import (
    facade_coverage,
    intersection_passes,
    kerb_profiles,
    one_sided,
)
from slam_core.trajectory import Trajectory

LIDAR_CHUNK_SCANS = 2048  # bounds memory: one chunk of ranges and its text at a time
RANGE_DECIMALS = 3  # mm
FOG_DECIMALS = 12  # rad; 1e-12 per sample stays below 1e-6 rad over a long drive
# Append only. The stereo streams are drawn from only when images are rendered.
_STREAMS = (
    "world", "route", "truth", "clock", "encoder", "fog", "lidar", "stereo_look", "stereo_camera",
)  # fmt: skip
STEREO_DIR = "stereo_images"
STREET_REACH_M = 30.0  # kerb profiles (world stats): a side is bare if nothing this close


class _Timer:
    def __init__(self, verbose: bool) -> None:
        self.verbose = verbose
        self.seconds: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        start = time.perf_counter()
        yield
        self.seconds[name] = round(time.perf_counter() - start, 3)
        if self.verbose:
            print(f"synth: {name:<14} {self.seconds[name]:8.2f} s", flush=True)


@dataclass(frozen=True)
class Scene:
    """The world and the drive through it, in the world frame of the first vehicle pose.

    What a later stage (e.g. rendering stereo images) needs to see what the lidar saw.
    """

    city: City
    drive: Drive
    grid: BoxGrid
    # What describes the world beyond the config (worlds.build_world); empty for 'city'.
    description: dict[str, Any] = dataclasses.field(default_factory=dict)


def _streams(seed: int) -> dict[str, np.random.Generator]:
    # Child i of a SeedSequence depends only on i, so streams added at the end of
    # _STREAMS later leave every existing one, and so every existing file, unchanged.
    children = np.random.SeedSequence(seed).spawn(len(_STREAMS))
    return {name: np.random.default_rng(c) for name, c in zip(_STREAMS, children, strict=True)}


def _scene(rngs: dict[str, np.random.Generator], duration_s: float, config: SynthConfig) -> Scene:
    city, description = build_world(rngs["world"], config)
    drive = plan_drive(rngs["route"], city, duration_s, config)
    # World frame = the first vehicle pose (the route starts eastwards, yaw 0).
    start_xy = drive.xy[0].copy()
    city = city.shifted(-start_xy[0], -start_xy[1])
    drive = dataclasses.replace(drive, xy=drive.xy - start_xy)
    return Scene(city, drive, build_grid(city.boxes), description)


def build_scene(seed: int, duration_s: float, config: SynthConfig | None = None) -> Scene:
    """The exact city and drive that ``generate_drive`` with these arguments simulates."""
    return _scene(_streams(seed), duration_s, config or SynthConfig())


def scene_look(seed: int, scene: Scene, config: SynthConfig | None = None) -> SceneLook:
    """The appearance (ground pattern, facades) ``generate_drive`` renders for this seed;
    ``scene`` from ``build_scene`` with the same seed."""
    return draw_look(
        _streams(seed)["stereo_look"], scene.city, (config or SynthConfig()).sidewalk_m
    )


def _draw_truth(rng: np.random.Generator, config: SynthConfig) -> TrueSensorParams:
    errors = [
        signed_uniform(rng, config.diameter_error_min, config.diameter_error_max) for _ in range(2)
    ]
    bias = signed_uniform(rng, config.gyro_bias_min_rad_s, config.gyro_bias_max_rad_s)
    if config.random_initial_counts:
        initial = (int(rng.integers(0, 2**20)), int(rng.integers(0, 2**20)))
        phase = (float(rng.random()), float(rng.random()))
    else:
        initial, phase = (0, 0), (0.0, 0.0)
    return TrueSensorParams(
        left_diameter_m=config.left_diameter_m * (1.0 + errors[0]),
        right_diameter_m=config.right_diameter_m * (1.0 + errors[1]),
        gyro_bias_rad_s=bias,
        initial_counts=initial,
        tick_phase=phase,
    )


# Over 80 lines: the generator's stages in their order, each a few calls, timed and
# recorded in synth.json; it is a tool above the core (byte-for-byte output is tested).
def generate_drive(
    out: Path,
    duration_s: float,
    seed: int,
    config: SynthConfig | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """Generate a drive of ``duration_s`` seconds into the folder ``out``.

    Deterministic in (``seed``, ``config``, ``duration_s``): the same inputs give
    byte-identical files. Returns a report (also stored, with the config, in
    ``out/synth.json``): row counts, stamps, route length, stops, the true wheel diameters
    and gyro bias, world statistics and stage timings.
    """
    config = config or SynthConfig()
    if not np.isfinite(duration_s) or duration_s <= 0:
        raise ParameterError(f"duration must be a positive number of seconds, got {duration_s}")
    if seed < 0:
        raise ParameterError(f"seed must be >= 0, got {seed}")
    rngs = _streams(seed)
    timer = _Timer(progress)
    out = Path(out)
    sensor_dir = out / "sensor_data"
    sensor_dir.mkdir(parents=True, exist_ok=True)

    with timer.stage("world+route"):
        scene = _scene(rngs, duration_s, config)
        city, drive, grid = scene.city, scene.drive, scene.grid

    truth = _draw_truth(rngs["truth"], config)
    calibration = config.nominal_calibration()
    clock_rng = rngs["clock"]
    t0 = config.start_ns + int(clock_rng.integers(0, max(config.start_offset_max_ns, 1)))
    # The encoder clock starts the drive: its first stamp is time 0 and the first true
    # pose is the world origin, as dead reckoning assumes. The lidar and gyro clocks run
    # with their own phase and drop anything before that first stamp.
    phases = {
        "encoder": 0,
        "lidar": int(clock_rng.uniform(0, 1e9 / config.lidar_hz)),
        "fog": int(clock_rng.uniform(0, 1e9 / config.fog_hz)),
    }

    def stamps(name: str, hz: float) -> np.ndarray:
        t = clock(clock_rng, t0 + phases[name], hz, duration_s, config.stamp_jitter)
        return t[t <= t0 + int(duration_s * 1e9)]

    encoder_t = stamps("encoder", config.encoder_hz)
    lidar_t = stamps("lidar", config.lidar_hz)
    fog_t = stamps("fog", config.fog_hz)
    origin_ns = int(encoder_t[0])
    lidar_t, fog_t = lidar_t[lidar_t >= origin_ns], fog_t[fog_t >= origin_ns]

    def since_start(t_ns: np.ndarray) -> np.ndarray:
        return (t_ns - origin_ns).astype(np.float64) / 1e9

    with timer.stage("encoder+fog"):
        travel = drive.wheel_travel_at(since_start(encoder_t), config.wheel_base_m)
        counts = encoder_counts(
            rngs["encoder"], travel, truth, config.encoder_resolution, config.wheel_slip_sigma
        )
        fog_delta = fog_increments(
            rngs["fog"],
            fog_t,
            drive.pose_at(since_start(fog_t))[:, 2],
            calibration.vehicle_to_fog.rotation,
            truth.gyro_bias_rad_s,
            config.gyro_noise_rad,
            config.gyro_tilt_noise_rad,
        )
        with (sensor_dir / "encoder.csv").open("wb") as handle:
            write_csv_rows(handle, encoder_t, counts, 0)
        with (sensor_dir / "fog.csv").open("wb") as handle:
            write_csv_rows(handle, fog_t, fog_delta, FOG_DECIMALS)

    with timer.stage("ground truth"):
        truth_poses = drive.pose_at(since_start(encoder_t))
        write_tum(out / "ground_truth.tum", Trajectory(t_ns=encoder_t, poses=truth_poses))

    with timer.stage("lidar"):
        angles = calibration.lidar.beam_angles(config.n_beams)
        dirs = beam_directions(angles, calibration.vehicle_to_lidar.rotation)
        mount = calibration.vehicle_to_lidar.translation
        lidar_poses = drive.pose_at(since_start(lidar_t))
        chunks = range(0, len(lidar_t), LIDAR_CHUNK_SCANS)
        returns = 0
        with (sensor_dir / "lidar.csv").open("wb") as handle:
            for begin in _maybe_tqdm(chunks, progress):
                end = begin + LIDAR_CHUNK_SCANS
                true_ranges = cast_scans(grid, lidar_poses[begin:end], dirs, mount,
                                         config.lidar_max_range_m)  # fmt: skip
                measured = noisy_ranges(
                    rngs["lidar"], true_ranges, config.lidar_max_range_m,
                    config.range_noise_m, config.dropout_prob,
                )  # fmt: skip
                returns += int(np.count_nonzero(measured))
                write_csv_rows(handle, lidar_t[begin:end], measured, RANGE_DECIMALS)

    stereo_report: dict[str, Any] = {}
    if config.stereo_images:
        look = draw_look(rngs["stereo_look"], city, config.sidewalk_m)
        camera_rng = rngs["stereo_camera"]
        phase = int(camera_rng.uniform(0, 1e9 / config.stereo_hz))
        stereo_t = clock(camera_rng, t0 + phase, config.stereo_hz, duration_s, config.stamp_jitter)
        stereo_t = stereo_t[(stereo_t >= origin_ns) & (stereo_t <= t0 + int(duration_s * 1e9))]
        with timer.stage("stereo"):
            stereo_report = _write_stereo_images(
                out / STEREO_DIR, scene, look, calibration, stereo_t,
                drive.pose_at(since_start(stereo_t)), camera_rng, config, progress,
            )  # fmt: skip
        # A timing: reported, but kept out of synth.json (which must be reproducible).
        timer.seconds["stereo_render_ms_per_pair"] = stereo_report.pop("render_ms_per_pair")
        with timer.stage("texture truth"):
            truth_texture_grid = truth_texture(
                look.ground, truth_poses[:, :2], config.stereo_truth_resolution_m,
                config.stereo_truth_band_m,
            )  # fmt: skip
            np.save(out / TRUTH_TEXTURE, truth_texture_grid.rgb)
            np.save(out / TRUTH_ROAD_MASK, truth_texture_grid.road)
            meta = truth_texture_grid.metadata()
            meta["ground"] = look.ground.to_json()
            (out / TRUTH_TEXTURE_META).write_text(json.dumps(meta, indent=2) + "\n")
            stereo_report["truth_road_cells"] = int(np.count_nonzero(truth_texture_grid.road))

    with timer.stage("param"):
        write_param_dir(
            out / "param",
            calibration,
            rpy={"lidar": config.lidar_rpy_deg, "fog": config.fog_rpy_deg,
                 "stereo": config.stereo_rpy_deg},
            lidar_name=config.lidar_name,
        )  # fmt: skip

    moved = np.linalg.norm(np.diff(truth_poses[:, :2], axis=0), axis=1).sum()
    lo, hi = city.boxes[:, :2].min(axis=0), city.boxes[:, :2].max(axis=0)
    report: dict[str, Any] = {
        "seed": seed,
        "duration_s": float(duration_s),
        "start_ns": int(min(lidar_t[0], encoder_t[0], fog_t[0])),
        "end_ns": int(max(lidar_t[-1], encoder_t[-1], fog_t[-1])),
        "counts": {
            "lidar_scans": len(lidar_t),
            "lidar_beams": config.n_beams,
            "lidar_return_fraction": round(returns / max(len(lidar_t) * config.n_beams, 1), 4),
            "encoder_rows": len(encoder_t),
            "fog_rows": len(fog_t),
            "stereo_pairs": int(stereo_report.get("pairs", 0)),
        },
        "route": {
            "length_m": round(float(moved), 3),
            "stops": [[round(float(t), 3), round(float(d), 3)] for t, d in drive.stops],
            "extent_m": [
                round(float(v), 1) for v in (*truth_poses[:, :2].min(0), *truth_poses[:, :2].max(0))
            ],
        },  # fmt: skip
        "true": {
            "left_diameter_m": truth.left_diameter_m,
            "right_diameter_m": truth.right_diameter_m,
            "wheel_base_m": config.wheel_base_m,
            "gyro_bias_rad_s": truth.gyro_bias_rad_s,
            "initial_counts": list(truth.initial_counts),
        },
        "nominal": {
            "left_diameter_m": config.left_diameter_m,
            "right_diameter_m": config.right_diameter_m,
        },
        "world": {
            "buildings": city.count(BUILDING),
            "parked_cars": city.count(PARKED_CAR),
            "poles": city.count(POLE),
            "extent_m": [round(float(v), 1) for v in (*lo, *hi)],
            "street_x_m": [round(float(v), 3) for v in city.street_x],
            "street_y_m": [round(float(v), 3) for v in city.street_y],
        },
        "timing_s": timer.seconds,
    }
    if config.world != "city":  # a city drive's record stays as it always was
        report["world"].update(
            world_record(scene, since_start(encoder_t), truth_poses[:, :2], config)
        )
    if config.stereo_images:
        report["stereo"] = {k: v for k, v in stereo_report.items() if k != "pairs"}
    # Timings vary run to run; keep them out of synth.json so the files stay reproducible.
    stored = {k: v for k, v in report.items() if k != "timing_s"}
    stored["config"] = config.to_json()
    (out / "synth.json").write_text(json.dumps(stored, indent=2) + "\n")
    return report


def world_record(
    scene: Scene, t_s: np.ndarray, xy: np.ndarray, config: SynthConfig
) -> dict[str, Any]:
    """The world style, what it offers a lidar along its streets, and the intersections
    the drive passes ((N,) times in s and (N, 2) true positions in m), for synth.json."""
    city = scene.city
    profiles = kerb_profiles(city, reach_m=STREET_REACH_M)
    sided = one_sided(profiles)
    passes = intersection_passes(city, t_s, xy, radius_m=float(city.width_x.max()))
    return {
        "name": config.world,
        "trees": city.count(TREE) // 2,  # a trunk and a crown each
        **scene.description,
        "streets": {
            "facade_coverage": round(facade_coverage(profiles, config.sidewalk_m + 2.0), 4),
            "one_sided_fraction": round(sided["fraction"], 4),
            "one_sided_longest_m": sided["longest_m"],
        },
        "intersections_passed": [
            {**p, "passes_s": [round(t, 3) for t in p["passes_s"]]} for p in passes
        ],
    }


def _write_stereo_images(
    folder: Path,
    scene: Scene,
    look: SceneLook,
    calibration: Calibration,
    stamps: np.ndarray,
    poses: np.ndarray,
    rng: np.random.Generator,
    config: SynthConfig,
    progress: bool,
) -> dict[str, Any]:
    """Render and write ``stereo_left/<ts>.png`` and ``stereo_right/<ts>.png`` (Bayer BG
    raw, one channel) for (N,) int64 ns ``stamps`` at (N, 3) true vehicle poses."""
    left_dir, right_dir = folder / "stereo_left", folder / "stereo_right"
    left_dir.mkdir(parents=True, exist_ok=True)
    right_dir.mkdir(parents=True, exist_ok=True)
    rays = stereo_rays(calibration)
    noise_seeds = rng.integers(0, 2**31, len(stamps))
    render_s = 0.0
    # PNG encoding (cv2 releases the GIL) overlaps the next frame's rendering.
    with ThreadPoolExecutor(max_workers=1) as writer:
        pending: list[tuple[Path, Future[bool]]] = []
        for i in _maybe_tqdm(range(len(stamps)), progress, "stereo pairs", "pair"):
            start = time.perf_counter()
            images = render_pair(rays, scene.grid, look, poses[i], config.stereo_max_distance_m,
                                 config.stereo_pixel_noise, int(noise_seeds[i]))  # fmt: skip
            raws = [bayer_bg(images[0]), bayer_bg(images[1])]
            render_s += time.perf_counter() - start
            name = f"{int(stamps[i])}.png"
            for path, raw in ((left_dir / name, raws[0]), (right_dir / name, raws[1])):
                pending.append((path, writer.submit(cv2.imwrite, str(path), raw)))
            if len(pending) > 8:
                _check_written(pending[:-8])
                del pending[:-8]
        _check_written(pending)
    return {
        "pairs": len(stamps),
        "image_size": [rays.width, rays.height],
        "render_ms_per_pair": round(1e3 * render_s / max(len(stamps), 1), 1),
    }


def _check_written(pending: list[tuple[Path, Future[bool]]]) -> None:
    for path, job in pending:
        if not job.result():
            raise OSError(f"cv2.imwrite could not write {path}")


def _maybe_tqdm(
    items: range, progress: bool, desc: str = "lidar chunks", unit: str = "chunk"
) -> Any:
    if not progress:
        return items
    return tqdm(items, desc=desc, unit=unit)
