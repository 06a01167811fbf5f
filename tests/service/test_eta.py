"""The all-stages ETA on job records whose true remaining time is known."""

from __future__ import annotations

from typing import Any

import pytest

from service.eta import eta_all_stages, fan_out_accounts, stage_accounts
from service.params import effective_params, expected_updates, stage_weights
from slam_core.config import RunParams

STAGES = ["slam", "texture", "render"]


def _record(
    weights: dict[str, float], progress: dict[str, float], seconds: dict[str, float]
) -> dict[str, Any]:
    return {"stages": STAGES, "stage_weights": weights, "stage_progress": progress,
            "stage_seconds": seconds}  # fmt: skip


@pytest.mark.parametrize("speed", [0.5, 1.0, 3.0])
def test_exact_weights_give_the_true_remaining_time(speed: float) -> None:
    """A machine ``speed`` times slower than the weights say, at a constant pace: the ETA
    is the true remaining time at every point of every stage."""
    weights = {"slam": 10.0, "texture": 60.0, "render": 5.0}
    total = speed * sum(weights.values())
    for stage_index, stage in enumerate(STAGES):
        for fraction in (0.25, 0.5, 1.0):
            progress = {s: 1.0 for s in STAGES[:stage_index]} | {stage: fraction}
            seconds = {s: speed * weights[s] * progress[s] for s in progress}
            left = total - sum(seconds.values())
            eta = eta_all_stages(_record(weights, progress, seconds))
            assert eta == pytest.approx(left, abs=0.1)


def test_a_stage_slower_than_expected_counts_at_its_own_rate() -> None:
    weights = {"slam": 10.0, "texture": 60.0, "render": 5.0}
    # slam as expected; texture half done and twice as slow as its weight says: the rest
    # of it, and render after it, at the pace the job shows now
    record = _record(weights, {"slam": 1.0, "texture": 0.5}, {"slam": 10.0, "texture": 60.0})
    assert eta_all_stages(record) == pytest.approx(60.0 + 5.0 * 2.0, abs=0.1)


def test_the_pace_leaves_out_a_slow_first_step() -> None:
    """The job's first step also opens the dataset and loads the kernels: once later steps
    ran, the ETA follows their mean pace, not the first step's."""
    weights = {"slam": 10.0, "texture": 60.0, "render": 5.0}
    job: dict[str, Any] = {"stages": STAGES, "stage_weights": weights, "stage": "slam"}
    job.update(stage_accounts(job, "slam", 4.0, 0.25))  # 2.5 s of work and 1.5 s of setup
    job.update(stage_accounts(job, "slam", 3.0, 0.5))  # steps vary: their mean counts
    job.update(stage_accounts(job, "slam", 2.0, 0.75))
    assert job["stage_pace"] == {"slam": 10.0}
    assert eta_all_stages(job) == pytest.approx(2.5 + 65.0, abs=0.1)


def test_no_eta_before_any_progress() -> None:
    assert eta_all_stages(_record({"slam": 1.0}, {}, {})) is None
    assert eta_all_stages({"stages": STAGES}) is None


def test_stage_accounts_add_up() -> None:
    job: dict[str, Any] = {}
    for seconds, fraction in ((2.0, 0.5), (3.0, 1.0)):
        job.update(stage_accounts(job, "slam", seconds, fraction))
    assert job == {
        "stage_progress": {"slam": 1.0},
        "stage_seconds": {"slam": 5.0},
        "stage_pace": {},  # none yet: the first step sets up, the last one wraps up
        "stage_first": {"slam": [2.0, 0.5]},
    }


def test_effective_params_and_stage_weights_follow_the_facts() -> None:
    params = RunParams(particles=50, max_scans=1000, frame_every=0)
    car = {"profile": {"name": "car"}}
    effective = effective_params(params, car)
    assert effective == RunParams(**effective).model_dump(mode="json")
    assert effective["texture"]["enabled"] is True and effective["profile"] == "car"
    # the indoor profile chosen at ingest fills the fields the request left unset
    indoor = effective_params(params, {"profile": {"name": "indoor"}})
    assert indoor["resolution"] == 0.05 and indoor["particles"] == 50
    # a dataset without a profile choice: only the given fields, the worker chooses
    assert effective_params(params, {}) == {"particles": 50, "max_scans": 1000, "frame_every": 0}
    weights = stage_weights(params, {"scans": 5000, "images": 40})
    no_images = stage_weights(params, {"scans": 5000, "images": 0})
    assert weights["slam"] == no_images["slam"] > 0  # 1000 scans (max_scans) at 50 particles
    assert weights["texture"] > 0 == no_images["texture"]
    assert weights["render"] > no_images["render"]


def test_fan_out_accounts_are_set_not_added() -> None:
    """Parts finishing on several workers each write the stage's whole figure (what it had
    before the fan-out plus the wall time since), so none is counted twice."""
    job: dict[str, Any] = {"stage_seconds": {"slam": 4.0, "texture": 1.0}, "fan_out_base_s": 1.0}
    for wall, fraction in ((2.0, 0.25), (3.0, 0.5), (3.0, 0.5)):
        job.update(fan_out_accounts(job, "texture", wall, fraction))
    assert job["stage_seconds"] == {"slam": 4.0, "texture": 4.0}
    assert job["stage_progress"] == {"texture": 0.5}


def test_stages_before_the_current_one_count_as_done() -> None:
    """A late part's write after its stage was joined cannot make the ETA count that
    stage again."""
    weights = {"slam": 10.0, "texture": 60.0, "render": 5.0}
    stale = _record(weights, {"slam": 1.0, "texture": 0.9}, {"slam": 10.0, "texture": 60.0})
    assert eta_all_stages({**stale, "stage": "render"}) == pytest.approx(5.0, abs=0.1)
    assert eta_all_stages({**stale, "stage": "texture"}) > 5.0


def test_expected_updates_follow_the_travel_between_scans() -> None:
    params = RunParams()  # an update every 0.5 m
    facts = {"profile": {"facts": {"travel_per_scan_m": 0.1}}}
    assert expected_updates(params, facts, 1000) == 200
    assert (
        expected_updates(params, {"profile": {"facts": {"travel_per_scan_m": 2.0}}}, 1000) == 1000
    )
    assert expected_updates(params, {}, 1000) == 1000  # unknown travel: every scan
    assert expected_updates(RunParams(update_distance=0.0), facts, 1000) == 1000
    # a 20 Hz drive (most scans updated) weighs more than a 100 Hz one of the same scans
    assert (
        stage_weights(params, {"scans": 1000, "profile": {"facts": {"travel_per_scan_m": 0.5}}})[
            "slam"
        ]
        > stage_weights(params, {"scans": 1000, **facts})["slam"]
    )
