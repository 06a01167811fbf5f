"""The time a job has left, over all its stages."""

from __future__ import annotations

from typing import Any


def eta_all_stages(job: dict[str, Any]) -> float | None:
    """Seconds left: each stage's remaining share of its expected work, times this job's
    speed on that stage.

    Reads from the record: ``stages``, ``stage_weights`` (expected seconds of each stage,
    from the dataset's facts), ``stage_progress`` (fraction done of each),
    ``stage_seconds`` (seconds spent on each) and ``stage_pace`` (seconds per whole stage
    at the mean rate of its steps after the first, :func:`stage_accounts`). A stage that
    has made progress is timed at its pace, or before it has one at its mean rate; a stage
    not started yet at the rate of the latest stage measured, expected seconds scaled by
    the speed this job shows, so a slow machine or a heavy setting scales it too.
    """
    weights: dict[str, float] = job.get("stage_weights") or {}
    fractions: dict[str, float] = dict(job.get("stage_progress") or {})
    seconds: dict[str, float] = job.get("stage_seconds") or {}
    pace: dict[str, float] = job.get("stage_pace") or {}
    stages: list[str] = job.get("stages") or list(weights)
    current = job.get("stage")
    if current in stages:  # stages before the current one are over, whatever a late
        for stage in stages[: stages.index(current)]:  # part of one wrote
            fractions[stage] = 1.0
    rates: dict[str, float] = {}
    for stage in stages:
        weight, fraction = weights.get(stage, 0.0), fractions.get(stage, 0.0)
        if weight > 0.0 and pace.get(stage, 0.0) > 0.0:
            rates[stage] = pace[stage] / weight
        elif weight * fraction > 0.0 and seconds.get(stage, 0.0) > 0.0:
            rates[stage] = seconds[stage] / (weight * fraction)
    if not rates:
        return None
    job_rate = rates[[s for s in stages if s in rates][-1]]
    left = 0.0
    for stage in stages:
        fraction = min(max(fractions.get(stage, 0.0), 0.0), 1.0)
        left += weights.get(stage, 0.0) * (1.0 - fraction) * rates.get(stage, job_rate)
    return round(left, 1)


def stage_accounts(
    job: dict[str, Any], stage: str, seconds: float, fraction: float
) -> dict[str, dict[str, float]]:
    """The record's ``stage_progress``, ``stage_seconds`` and ``stage_pace`` after a step of
    ``stage`` that took ``seconds`` and left the stage ``fraction`` done.

    The pace is the stage's mean rate over its steps after the first (the first step of a
    job also opens the dataset and loads the compiled kernels; the steps' own costs vary
    with what the drive does in them, so a mean, not the latest step). A stage's last
    step also wraps it up (the final result, the next stage's plan): not counted."""
    progress = dict(job.get("stage_progress") or {})
    spent = dict(job.get("stage_seconds") or {})
    pace = dict(job.get("stage_pace") or {})
    first = dict(job.get("stage_first") or {})
    fraction = min(max(fraction, 0.0), 1.0)
    if stage not in first:
        first[stage] = [round(seconds, 3), round(fraction, 6)]
    elif fraction < 1.0 and fraction > first[stage][1] + 1e-6:
        later = spent.get(stage, 0.0) + seconds - first[stage][0]
        pace[stage] = round(later / (fraction - first[stage][1]), 3)
    progress[stage] = round(fraction, 6)
    spent[stage] = round(spent.get(stage, 0.0) + seconds, 3)
    return {
        "stage_progress": progress,
        "stage_seconds": spent,
        "stage_pace": pace,
        "stage_first": first,
    }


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
    pace = dict(job.get("stage_pace") or {})
    fraction = min(max(fraction, 0.0), 1.0)
    progress[stage] = round(fraction, 6)
    spent[stage] = round(float(job.get("fan_out_base_s") or 0.0) + max(wall, 0.0), 3)
    if fraction > 0.0:  # the parts run at once: their pace is the wall time over the share
        pace[stage] = round(max(wall, 0.0) / fraction, 3)
    return {"stage_progress": progress, "stage_seconds": spent, "stage_pace": pace}
