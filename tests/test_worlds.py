"""World styles and drive options of the generator: each world builds deterministically
and has the property it claims; the options are checked; the city is unchanged."""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from slam_core.cli import main as slam_main
from slam_core.errors import ParameterError
from slam_core.synth import SynthConfig, build_scene, generate_drive
from slam_core.synth.config import WORLDS
from slam_core.synth.options import add_drive_arguments, config_from_arguments
from slam_core.synth.world import BUILDING, TREE
from slam_core.synth.worldstats import (
    facade_coverage,
    intersection_passes,
    kerb_profiles,
    layout_mismatch,
    one_sided,
)

# sha256 of a city drive (8 s, seed 3, default config) as the generator wrote it before
# the world styles existed (commit d297581): the city world must stay byte-identical.
CITY_SEED3_8S = {
    "sensor_data/lidar.csv": "12bb59df7cbecbb1790f3d5b739033dc1d89bd30beb48ed8d8595e59e3c833d8",
    "sensor_data/encoder.csv": "5e1257de8e03060b9e177489a9f46e77ca85e90d9ba24185d689a65ada15b3d8",
    "sensor_data/fog.csv": "226690305e0af402ddb78247fa78de1083ff3dfcda1c41f1c3985c3e77c53944",
    "ground_truth.tum": "b3b5359034326645520a5b1e756b00da52b1a06eef33d641ba1ee7642711bedf",
    "synth.json": "e81d8be073f102241e38d6c3f35f4b482c0d9c1286defecfe732544e779c56a5",
}


def test_city_drive_is_byte_identical_to_the_original_generator(tmp_path: Path) -> None:
    generate_drive(tmp_path, 8.0, 3, SynthConfig(world="city"))
    for name, digest in CITY_SEED3_8S.items():
        assert hashlib.sha256((tmp_path / name).read_bytes()).hexdigest() == digest, name


@pytest.mark.parametrize("world", WORLDS)
def test_every_world_builds_deterministically(world: str) -> None:
    config = SynthConfig(world=world)
    first, again, other = (build_scene(s, 60.0, config) for s in (4, 4, 5))
    assert np.array_equal(first.city.boxes, again.city.boxes)
    assert np.array_equal(first.drive.xy, again.drive.xy)
    assert not np.array_equal(first.drive.xy[-1], other.drive.xy[-1])
    assert len(first.city.boxes) > 100 and first.city.count(BUILDING) > 20
    # The drive stays on the streets: every pose is on a street centre line's road.
    xy = first.drive.xy
    on_x = np.abs(xy[:, None, 0] - first.city.street_x[None]).min(1)
    on_y = np.abs(xy[:, None, 1] - first.city.street_y[None]).min(1)
    assert np.all(np.minimum(on_x, on_y) <= first.city.width_x.max() / 2 + 1e-6)


def test_grid_streets_are_lined_by_facades_unlike_the_city() -> None:
    coverage = {
        w: facade_coverage(kerb_profiles(build_scene(1, 30.0, SynthConfig(world=w)).city), 5.0)
        for w in ("grid", "city", "suburb")
    }
    assert coverage["grid"] > 0.9, coverage
    assert coverage["city"] < 0.7 and coverage["suburb"] < 0.1, coverage


def test_suburb_has_long_one_sided_stretches_and_trees() -> None:
    stats = {}
    for w in ("suburb", "grid"):
        city = build_scene(1, 30.0, SynthConfig(world=w)).city
        stats[w] = one_sided(kerb_profiles(city, reach_m=30.0))
    assert stats["suburb"]["longest_m"] >= 60.0, stats
    assert stats["suburb"]["fraction"] > 0.3 > 0.1 > stats["grid"]["fraction"], stats
    suburb = build_scene(1, 30.0, SynthConfig(world="suburb")).city
    assert suburb.count(TREE) > 100
    assert suburb.boxes[suburb.kinds == BUILDING, 7].max() <= 8.0  # low houses


def test_lookalike_route_passes_two_identical_intersections_and_revisits() -> None:
    scene = build_scene(1, 120.0, SynthConfig(world="lookalike"))
    t = np.linspace(0.0, 120.0, 2400)
    passes = intersection_passes(scene.city, t, scene.drive.pose_at(t)[:, :2], radius_m=10.0)
    assert len(passes) >= 2
    assert any(len(p["passes_s"]) >= 2 for p in passes)  # a true revisit
    # Two different intersections passed in the first lap, one block apart...
    first_lap = sorted((p["passes_s"][0], p["xy_m"]) for p in passes)
    (t_a, a_xy), (t_b, b_xy) = first_lap[:2]
    assert t_b - t_a < 30.0 and np.hypot(a_xy[0] - b_xy[0], a_xy[1] - b_xy[1]) > 50.0
    # ... and every intersection of the drive has the same boxes around it.
    a = np.array(a_xy)
    for p in passes:
        assert layout_mismatch(scene.city, a, np.array(p["xy_m"]), radius_m=60.0) < 1e-6
    # The same comparison tells the city's intersections apart.
    city = build_scene(1, 120.0, SynthConfig(world="city")).city
    c, d = (
        np.array([city.street_x[1], city.street_y[1]]),
        np.array([city.street_x[2], city.street_y[1]]),
    )
    assert layout_mismatch(city, c, d, radius_m=60.0) > 1.0


def test_world_drive_records_world_and_sensor_settings(tmp_path: Path) -> None:
    config = SynthConfig(world="mixed", lidar_hz=10.0).with_wheel_error(0.01)
    config = config.with_gyro_bias_deg_h(20.0)
    report = generate_drive(tmp_path, 40.0, 2, config)
    stored = json.loads((tmp_path / "synth.json").read_text())
    assert stored["config"]["world"] == "mixed" and stored["config"]["lidar_hz"] == 10.0
    assert stored["world"]["name"] == "mixed"
    assert set(stored["world"]["column_styles"]) == {"city", "grid", "suburb"}
    assert stored["world"]["intersections_passed"]
    assert report["counts"]["lidar_scans"] == pytest.approx(40.0 * 10.0, abs=2)
    for side in ("left", "right"):
        error = stored["true"][f"{side}_diameter_m"] / stored["nominal"][f"{side}_diameter_m"] - 1
        assert 0.004 - 1e-12 <= abs(error) <= 0.01 + 1e-12
    bias_deg_h = abs(stored["true"]["gyro_bias_rad_s"]) * 180.0 / np.pi * 3600.0
    assert 10.0 - 1e-9 <= bias_deg_h <= 20.0 + 1e-9
    from slam_core.io.dataset import open_dataset

    assert open_dataset(tmp_path).lidar_ranges.shape[0] == report["counts"]["lidar_scans"]


def _parse(*argv: str) -> SynthConfig:
    parser = argparse.ArgumentParser()
    add_drive_arguments(parser)
    return config_from_arguments(parser.parse_args(list(argv)), SynthConfig())


def test_drive_options_set_the_config() -> None:
    config = _parse(
        *("--world", "grid", "--lidar-hz", "20", "--speed-max", "15", "--speed-min", "10"),
        *("--wheel-error", "0.01", "--gyro-bias-deg-h", "20"),
    )
    assert (config.world, config.lidar_hz, config.speed_max_mps) == ("grid", 20.0, 15.0)
    assert config.speed_min_mps == 10.0 and config.diameter_error_max == 0.01
    assert config.gyro_bias_max_rad_s == pytest.approx(np.deg2rad(20.0) / 3600.0)
    assert _parse() == SynthConfig()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--lidar-hz", "0"], "--lidar-hz"),
        (["--lidar-hz", "nan"], "--lidar-hz"),
        (["--speed-max", "31"], "--speed-max"),
        (["--speed-max", "5"], "the default --speed-min"),
        (["--speed-min", "12", "--speed-max", "10"], "--speed-min (12 m/s) exceeds"),
        (["--wheel-error", "-0.01"], "--wheel-error"),
        (["--gyro-bias-deg-h", "5000"], "--gyro-bias-deg-h"),
    ],
)
def test_bad_drive_options_name_the_option(argv: list[str], message: str) -> None:
    with pytest.raises(ParameterError, match=message.replace("(", r"\(").replace(")", r"\)")):
        _parse(*argv)


def test_slam_synth_refuses_a_bad_option_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = slam_main(["synth", str(tmp_path / "d"), "--no-stereo", "--lidar-hz", "-1"])
    err = capsys.readouterr().err
    assert rc == 2 and err.strip() == (
        "slam synth: error: --lidar-hz must be a rate in (0, 1000] Hz, got -1"
    )
    assert not (tmp_path / "d").exists()


def test_config_refuses_an_unknown_world() -> None:
    with pytest.raises(ParameterError, match="world must be one of city, grid"):
        SynthConfig(world="moon")  # type: ignore[arg-type]
