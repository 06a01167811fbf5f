"""The all-stages ETA on job records whose true remaining time is known."""

from __future__ import annotations

from typing import Any

import pytest

from service.eta import eta_all_stages, stage_accounts
from service.params import effective_params, stage_weights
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
    # slam as expected; texture half done and twice as slow as its weight says
    record = _record(weights, {"slam": 1.0, "texture": 0.5}, {"slam": 10.0, "texture": 60.0})
    assert eta_all_stages(record) == pytest.approx(60.0 + 5.0 * 70.0 / 40.0, abs=0.1)


def test_no_eta_before_any_progress() -> None:
    assert eta_all_stages(_record({"slam": 1.0}, {}, {})) is None
    assert eta_all_stages({"stages": STAGES}) is None


def test_stage_accounts_add_up() -> None:
    job: dict[str, Any] = {}
    for seconds, fraction in ((2.0, 0.5), (3.0, 1.0)):
        job.update(stage_accounts(job, "slam", seconds, fraction))
    assert job == {"stage_progress": {"slam": 1.0}, "stage_seconds": {"slam": 5.0}}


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
