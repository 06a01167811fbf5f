"""Run profiles chosen from the data: a car drive gets the car settings, a laser log at
walking speed the indoor ones, explicit options always win, and resolving is idempotent."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import pytest
from shared_paths import CARMEN

from service.params import effective_params
from slam_core.config import RunParams
from slam_core.io.dataset import open_dataset
from slam_core.pipeline import prepare_inputs, run_slam
from slam_core.profiles import (
    CAR_GOOD_GYRO,
    INDOOR,
    apply_profile,
    good_gyro,
    log_facts,
    resolve,
)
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
    # the generator's default gyro drifts 31-62 deg/h: more than a good one
    assert facts.still_heading_drift_deg_h is not None and not good_gyro(facts)
    params, choice = resolve(RunParams(), inputs)
    assert choice.name == "car" and choice.applied == {}
    assert params == RunParams(profile="car")  # the defaults are the car profile
    assert "no gyro heading prior" in choice.reasons[-1]


@pytest.mark.parametrize(("bias_deg_h", "good"), [(10.0, True), (600.0, False)])
def test_a_car_with_a_good_gyro_gets_the_heading_prior(
    tmp_path: Path, bias_deg_h: float, good: bool
) -> None:
    """The drift measured while the car stands still tells a fibre-optic gyro (a few
    deg/h) from a MEMS one (hundreds): only the first gets the heading prior and the
    settings measured with it; options the user gives still win."""
    drive = tmp_path / "drive"
    config = SynthConfig(lidar_hz=20.0).with_gyro_bias_deg_h(bias_deg_h)
    generate_drive(drive, 25.0, 4, config, progress=False)
    inputs = _inputs(drive)
    drift = log_facts(inputs).still_heading_drift_deg_h
    assert drift is not None and 0.5 * bias_deg_h <= drift <= 1.5 * bias_deg_h
    params, choice = resolve(RunParams(), inputs)
    assert choice.name == "car" and choice.applied == (CAR_GOOD_GYRO if good else {})
    assert (params.heading_sigma_deg is not None) is good
    given, _ = resolve(RunParams(heading_sigma_deg=None, free_stop=0.0), inputs)
    assert given.heading_sigma_deg is None and given.free_stop == 0.0
    # the service applies the same from the facts stored at ingest
    effective = effective_params(RunParams(), {"profile": choice.to_json()})
    assert {k: effective[k] for k in CAR_GOOD_GYRO} == {
        k: getattr(params, k) for k in CAR_GOOD_GYRO
    }


@pytest.mark.parametrize(("noise_deg_sqrt_h", "good"), [(0.07, True), (1.0, False)])
def test_a_car_that_never_stops_is_judged_by_its_gyro_noise(
    tmp_path: Path, noise_deg_sqrt_h: float, good: bool
) -> None:
    """No still seconds, so no drift to measure: the gyro's white noise, measured on its
    own samples while driving, tells a fibre-optic gyro from a MEMS one (on the
    independent simulator's drives without stops the car profile without the heading
    prior was 6.8 times worse than dead reckoning: bench/RESULTS.md, session 11)."""
    drive = tmp_path / "drive"
    per_sample = math.radians(noise_deg_sqrt_h) / 60.0 * math.sqrt(1e-3)  # at 1 kHz
    config = dataclasses.replace(
        SynthConfig(lidar_hz=20.0).with_gyro_bias_deg_h(10.0),
        stop_prob=0.0,
        first_stop=False,
        gyro_noise_rad=per_sample,
    )
    generate_drive(drive, 25.0, 4, config, progress=False)
    inputs = _inputs(drive)
    facts = log_facts(inputs)
    assert facts.still_heading_drift_deg_h is None
    assert facts.gyro_noise_deg_sqrt_h == pytest.approx(noise_deg_sqrt_h, rel=0.15)
    params, choice = resolve(RunParams(), inputs)
    assert choice.applied == (CAR_GOOD_GYRO if good else {})
    assert "gyro noise" in choice.reasons[-1]
    assert choice.reasons[-1].endswith(": a good gyro" if good else ": no gyro heading prior")
    # the facts as the service stores them say the same
    assert good_gyro(choice.to_json()["facts"]) is good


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
    assert forced == apply_profile(RunParams(), "car", forced_choice.facts)[0]
    assert forced_choice.name == "car" and forced_choice.reasons[0] == "set by the user"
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
