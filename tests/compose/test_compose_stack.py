"""The deployment users run: the images and docker-compose.yml, driven over HTTP.

Every job's artefacts must equal those of an uninterrupted in-process run with the same
seed, whatever was killed or restarted on the way.
"""

from __future__ import annotations

import hashlib
import time
import zipfile
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from compose_harness import CHUNK_SCANS, JOB_PARAMS, Stack

from service.storage import sha256_file

pytestmark = pytest.mark.compose


def _wait_for(
    stack: Stack, job_id: str, predicate: Callable[[dict[str, Any]], bool], timeout: float = 600
) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            job = stack.client.job(job_id)
        except Exception:  # noqa: BLE001 - the API may be restarting
            time.sleep(0.5)
            continue
        if predicate(job):
            return job
        if job["state"] in ("failed", "canceled"):
            raise AssertionError(f"job ended {job['state']}: {job.get('error')}")
        time.sleep(0.2)
    raise TimeoutError(f"job {job_id}: condition not met in {timeout} s")


def _new_job(stack: Stack, dataset: dict[str, Any]) -> str:
    job = stack.client.create_job(str(dataset["id"]), JOB_PARAMS, chunk_scans=CHUNK_SCANS)
    return str(job["id"])


def _assert_identical(stack: Stack, job_id: str, out: Path, reference: dict[str, Any]) -> None:
    stack.client.download(job_id, out)
    for name, digest in reference["files"].items():
        assert sha256_file(out / name) == digest, f"{name} differs from the uninterrupted run"
    with zipfile.ZipFile(out / "frames.zip") as zf:
        frames = {n: hashlib.sha256(zf.read(n)).hexdigest() for n in sorted(zf.namelist())}
    assert frames == reference["frames"], "the frames differ from the uninterrupted run"


def _assert_each_step_once(stack: Stack, job_id: str) -> None:
    steps = Counter(e["step"] for e in stack.chunk_log(job_id))
    assert steps and all(n == 1 for n in steps.values()), steps


def test_upload_run_download(
    stack: Stack, dataset: dict[str, Any], reference: dict[str, Any], tmp_path: Path
) -> None:
    assert dataset["facts"]["scans"] > 0
    job_id = _new_job(stack, dataset)
    job = _wait_for(stack, job_id, lambda j: j["state"] == "succeeded")
    assert job["progress"] == pytest.approx(100.0)
    _assert_identical(stack, job_id, tmp_path, reference)
    for name in ("occupancy.png", "trajectory.tum", "summary.json"):
        assert (tmp_path / name).stat().st_size > 0
    _assert_each_step_once(stack, job_id)


def test_worker_sigkill_mid_job(
    stack: Stack, dataset: dict[str, Any], reference: dict[str, Any], tmp_path: Path
) -> None:
    job_id = _new_job(stack, dataset)
    _wait_for(stack, job_id, lambda j: j["chunks_done"] >= 2)
    stack.compose("kill", "-s", "SIGKILL", "worker")
    killed_at = time.monotonic()
    before = stack.client.job(job_id)
    assert before["state"] in ("running", "queued")
    stack.compose("up", "-d", "--wait", "worker")
    # Shipped defaults: the new worker's sweeper re-sends the step once the dead holder's
    # lock expires, long before the 600 s visibility timeout.
    _wait_for(stack, job_id, lambda j: j["chunks_done"] > before["chunks_done"], timeout=90)
    resumed_s = time.monotonic() - killed_at
    print(f"compose: killed worker's job resumed {resumed_s:.1f} s after SIGKILL")
    assert resumed_s < 60, f"job resumed {resumed_s:.0f} s after the kill"
    _wait_for(stack, job_id, lambda j: j["state"] == "succeeded")
    _assert_identical(stack, job_id, tmp_path, reference)
    _assert_each_step_once(stack, job_id)


def test_redis_restart_mid_job(
    stack: Stack, dataset: dict[str, Any], reference: dict[str, Any], tmp_path: Path
) -> None:
    job_id = _new_job(stack, dataset)
    _wait_for(stack, job_id, lambda j: j["chunks_done"] >= 2)
    stack.compose("restart", "redis")
    _wait_for(stack, job_id, lambda j: j["state"] == "succeeded")
    assert dataset["id"] in [d["id"] for d in stack.client.datasets()]
    _assert_identical(stack, job_id, tmp_path, reference)


def test_api_restart_loses_nothing(
    stack: Stack, dataset: dict[str, Any], reference: dict[str, Any], tmp_path: Path
) -> None:
    job_id = _new_job(stack, dataset)
    _wait_for(stack, job_id, lambda j: j["chunks_done"] >= 1)
    stack.compose("restart", "api")
    stack.wait_api()
    assert job_id in [j["id"] for j in stack.client.jobs()]
    _wait_for(stack, job_id, lambda j: j["state"] == "succeeded")
    _assert_identical(stack, job_id, tmp_path, reference)


def test_two_workers_three_jobs(
    stack: Stack, dataset: dict[str, Any], reference: dict[str, Any], tmp_path: Path
) -> None:
    stack.compose("up", "-d", "--wait", "--scale", "worker=2")
    try:
        job_ids = [_new_job(stack, dataset) for _ in range(3)]
        workers: set[str] = set()
        for job_id in job_ids:
            _wait_for(stack, job_id, lambda j: j["state"] == "succeeded")
            _assert_identical(stack, job_id, tmp_path / job_id, reference)
            _assert_each_step_once(stack, job_id)
            workers |= {e["worker"] for e in stack.chunk_log(job_id)}
        assert len(workers) == 2, workers
    finally:
        stack.compose("up", "-d", "--wait", "--scale", "worker=1")
