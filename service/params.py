"""The parameters a job runs with, and the expected work of its stages.

``effective_params`` is the one place that turns a request's ``params`` into what the job
record keeps and the worker runs: every field, after the defaults (a profile chosen from
the dataset's facts would be applied here too).
"""

from __future__ import annotations

from typing import Any

from slam_core.config import RunParams
from slam_core.profiles import apply_profile

# Expected seconds per unit of work on this 2-core machine when quiet, from
# bench/bench_eta.py on stereo drives of 90 s (100 Hz), 120 s (20 Hz) and 1160 s (100 Hz)
# (bench/RESULTS.md, "Session 4: job ETA"). The ETA scales them by the speed the job shows,
# so only their ratios matter (and those depend on the load: under load the texture's
# multi-threaded matcher loses more than the single-threaded filter). The filter costs a
# little on every scan and more on the scans it updates on (the correlation search and
# the map update): a 20 Hz drive at 10 m/s updates on most scans, a 100 Hz one on few.
# Render grows with the texture (its files, the overlay, the points) and the frames.
SECONDS_PER_SCAN_PER_100_PARTICLES = 1.9e-4
SECONDS_PER_UPDATE_PER_100_PARTICLES = 5.2e-4
# a frame draws the whole map so far: on average half the route's, growing with it
SECONDS_PER_FRAME_PER_KM = 0.01
SECONDS_PER_PAIR = 0.062
SECONDS_RENDER_BASE = 0.8
SECONDS_RENDER_PER_FRAME = 0.01
SECONDS_RENDER_PER_PAIR = 0.013


def effective_params(params: RunParams, facts: dict[str, Any]) -> dict[str, Any]:
    """Every field of the run parameters after the profile and the defaults, as JSON.

    The profile is the request's, or for 'auto' the one chosen from the dataset at ingest
    (``facts['profile']``); options the request set win over it. A dataset stored before
    profiles existed has no choice in its facts: its record keeps only the fields given,
    and the worker chooses from the data.
    """
    name = params.profile
    if name == "auto":
        name = (facts.get("profile") or {}).get("name", "auto")
    if name == "auto":
        return params.model_dump(mode="json", exclude_unset=True)
    effective, _ = apply_profile(params, name, (facts.get("profile") or {}).get("facts"))
    return effective.model_dump(mode="json")


def stage_weights(params: RunParams, facts: dict[str, Any]) -> dict[str, float]:
    """Expected seconds of each stage from the dataset's facts (scans, stereo pairs)."""
    scans = int(facts.get("scans", 0)) // params.scan_stride
    if params.max_scans is not None:
        scans = min(scans, params.max_scans)
    pairs = int(facts.get("images", 0)) if params.texture.enabled else 0
    pairs = -(-pairs // params.texture.image_stride)
    frames = scans // params.frame_every + 1 if params.frame_every > 0 else 0
    updates = expected_updates(params, facts, scans)
    per_100 = (
        scans * SECONDS_PER_SCAN_PER_100_PARTICLES + updates * SECONDS_PER_UPDATE_PER_100_PARTICLES
    )
    slam = per_100 * max(params.particles, 10) / 100.0
    slam += frames * SECONDS_PER_FRAME_PER_KM * route_km(facts, scans)
    return {
        "slam": round(slam, 3),
        "texture": round(pairs * SECONDS_PER_PAIR, 3),
        "render": round(
            SECONDS_RENDER_BASE
            + frames * SECONDS_RENDER_PER_FRAME
            + pairs * SECONDS_RENDER_PER_PAIR,
            3,
        ),
    }


def travel_per_scan(facts: dict[str, Any]) -> float | None:
    """Metres travelled between scans, as the dataset's profile facts record (None when
    the ingest did not measure them)."""
    travel = ((facts.get("profile") or {}).get("facts") or {}).get("travel_per_scan_m")
    return None if travel is None else float(travel)


def expected_updates(params: RunParams, facts: dict[str, Any], scans: int) -> int:
    """How many of ``scans`` the filter is expected to update on: every one without an
    update spacing, else one per ``update_distance`` of the travel between scans the
    dataset's facts record (all of them when the facts do not say)."""
    if params.update_distance <= 0.0:
        return scans
    travel = travel_per_scan(facts)
    if travel is None:
        return scans
    return round(scans * min(1.0, travel / params.update_distance))


def route_km(facts: dict[str, Any], scans: int) -> float:
    """Kilometres driven over ``scans`` from the travel between scans the facts record (0
    when they do not say)."""
    travel = travel_per_scan(facts)
    return 0.0 if travel is None else travel * scans / 1000.0
