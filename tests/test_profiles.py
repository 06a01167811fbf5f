"""Run profiles chosen from the data: a car drive gets the car settings, a laser log at
walking speed the indoor ones, explicit options always win, and resolving is idempotent."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from shared_paths import CARMEN

from slam_core.config import RunParams
from slam_core.io.dataset import open_dataset
from slam_core.pipeline import prepare_inputs, run_slam
from slam_core.profiles import INDOOR, apply_profile, log_facts, resolve
from slam_core.synth import SynthConfig, generate_drive


@pytest.fixture(scope="module")
def car_drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("car") / "drive"
    generate_drive(out, 25.0, 3, SynthConfig(lidar_hz=20.0), progress=False)
    return out


def _inputs(path: Path):  # type: ignore[no-untyped-def]
    dataset = open_dataset(path)
    return prepare_inputs(dataset, RunParams())


def test_car_drive_gets_the_car_profile(car_drive: Path) -> None:
    inputs = _inputs(car_drive)
    facts = log_facts(inputs)
    assert facts.scan_rate_hz == pytest.approx(20.0, rel=0.05)
    assert facts.speed_p90_mps > 5.0 and facts.max_beam_elevation_deg > 20.0
    params, choice = resolve(RunParams(), inputs)
    assert choice.name == "car" and choice.applied == {}
    assert params == RunParams(profile="car")  # the defaults are the car profile


@pytest.mark.parametrize("log", ["intel", "aces"])
def test_laser_log_gets_the_indoor_profile(log: str) -> None:
    inputs = _inputs(CARMEN / f"{log}-corrected.log.gz")
    params, choice = resolve(RunParams(), inputs)
    assert choice.name == "indoor", choice.reasons
    assert choice.facts.speed_p90_mps < 3.0 and choice.facts.max_beam_elevation_deg < 1.0
    for key, value in INDOOR.items():
        assert getattr(params, key) == value
    assert "walking speed" in choice.reasons[0]


def test_explicit_options_win_and_resolving_is_idempotent() -> None:
    inputs = _inputs(CARMEN / "aces-corrected.log.gz")
    given = RunParams.parse({"resolution": 0.1, "loop_closure": False, "particles": 30})
    params, choice = resolve(given, inputs)
    assert params.resolution == 0.1 and params.loop_closure is False and params.particles == 30
    assert params.correlation == "field" and params.update_distance == 0.0
    assert "resolution" not in choice.applied and choice.applied["correlation"] == "field"
    again, second = resolve(params, inputs)
    assert again == params and second.applied == {}
    # a profile forced by the user is applied whatever the data says
    forced, forced_choice = resolve(RunParams(profile="car"), inputs)
    assert forced == RunParams(profile="car") and forced_choice.reasons == ("set by the user",)
    indoor, _ = apply_profile(RunParams(), "indoor")
    assert indoor.profile == "indoor" and indoor.resolution == INDOOR["resolution"]


def test_summary_records_the_profile_and_every_effective_parameter(tmp_path: Path) -> None:
    params = RunParams.parse(
        {"max_scans": 30, "loop_closure": False, "frame_every": 0, "video": False}
    )
    run_slam(CARMEN / "aces-corrected.log.gz", tmp_path, params, progress=False)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["profile"]["name"] == "indoor"
    assert summary["profile"]["applied"]["resolution"] == 0.05
    effective = summary["params"]
    assert effective["profile"] == "indoor" and effective["resolution"] == 0.05
    assert effective["loop_closure"] is False and effective["max_scans"] == 30
    assert set(effective) == set(RunParams.model_fields)
