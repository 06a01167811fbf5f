"""The time a job has left, over all its stages."""

from __future__ import annotations

from typing import Any


def eta_all_stages(job: dict[str, Any]) -> float | None:
    """Seconds left: each stage's remaining share of its expected work, times this job's
    speed on that stage.

    Reads from the record: ``stages``, ``stage_weights`` (expected seconds of each stage,
    from the dataset's facts), ``stage_progress`` (fraction done of each) and
    ``stage_seconds`` (seconds spent on each). A stage that has made progress is timed at
    its own measured rate; one not started yet at the job's rate so far (seconds spent
    over expected seconds done), so a slow machine or a heavy setting scales it too.
    """
    weights: dict[str, float] = job.get("stage_weights") or {}
    fractions: dict[str, float] = dict(job.get("stage_progress") or {})
    seconds: dict[str, float] = job.get("stage_seconds") or {}
    stages: list[str] = job.get("stages") or list(weights)
    current = job.get("stage")
    if current in stages:  # stages before the current one are over, whatever a late
        for stage in stages[: stages.index(current)]:  # part of one wrote
            fractions[stage] = 1.0
    expected_done = sum(weights.get(s, 0.0) * fractions.get(s, 0.0) for s in stages)
    spent = sum(seconds.get(s, 0.0) for s in stages)
    if expected_done <= 0.0 or spent <= 0.0:
        return None
    job_rate = spent / expected_done
    left = 0.0
    for stage in stages:
        weight, fraction = weights.get(stage, 0.0), min(max(fractions.get(stage, 0.0), 0.0), 1.0)
        measured = weight * fraction > 0.0 and seconds.get(stage, 0.0) > 0.0
        rate = seconds[stage] / (weight * fraction) if measured else job_rate
        left += weight * (1.0 - fraction) * rate
    return round(left, 1)


def stage_accounts(
    job: dict[str, Any], stage: str, seconds: float, fraction: float
) -> dict[str, dict[str, float]]:
    """The record's ``stage_progress`` and ``stage_seconds`` after a step of ``stage`` that
    took ``seconds`` and left the stage ``fraction`` done."""
    progress = dict(job.get("stage_progress") or {})
    spent = dict(job.get("stage_seconds") or {})
    progress[stage] = round(min(max(fraction, 0.0), 1.0), 6)
    spent[stage] = round(spent.get(stage, 0.0) + seconds, 3)
    return {"stage_progress": progress, "stage_seconds": spent}


def fan_out_accounts(
    job: dict[str, Any], stage: str, wall: float, fraction: float
) -> dict[str, dict[str, float]]:
    """The record's accounts while the parts of fanned-out ``stage`` run: the stage has
    taken ``wall`` seconds since it fanned out (on top of what it had before,
    ``fan_out_base_s``) and is ``fraction`` done.

    Set, not added: every part (and the join) writes the whole figure, so parts finishing
    at once on several workers cannot count a second twice.
    """
    progress = dict(job.get("stage_progress") or {})
    spent = dict(job.get("stage_seconds") or {})
    progress[stage] = round(min(max(fraction, 0.0), 1.0), 6)
    spent[stage] = round(float(job.get("fan_out_base_s") or 0.0) + max(wall, 0.0), 3)
    return {"stage_progress": progress, "stage_seconds": spent}
