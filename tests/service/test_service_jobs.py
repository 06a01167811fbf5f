"""Jobs end to end with real worker processes: run, kill, restart Redis, cancel, share.

The reference for every job is ``run_slam`` on the same drive with the same parameters,
in this process, without chunks: a job's artefacts must be byte-identical to it (the
summary differs only in timings), whatever was killed or restarted on the way.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import subprocess
import time
import zipfile
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest
import redis
from svc_harness import CHUNK_SCANS, JOB_PARAMS, KEYS, PYTHON, REPO, RedisServer, Worker

from service.client import SlamClient
from service.storage import sha256_file

pytestmark = pytest.mark.slow

VOLATILE = {"timings_s", "scans_per_second", "peak_memory_mb"}


def _stable_summary(path: Path) -> dict[str, Any]:
    summary = json.loads(path.read_text())
    summary = {k: v for k, v in summary.items() if k not in VOLATILE}
    summary["dataset"] = {k: v for k, v in summary["dataset"].items() if k != "root"}
    # Memory held by the grid's tile pool depends on how it grew (restored pools are
    # packed), not on the result.
    summary["map"].pop("bytes", None)
    summary["filter"].pop("map_bytes", None)
    return summary


@pytest.fixture(scope="session")
def reference(drive: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Checksums of an uninterrupted in-process run with the jobs' parameters."""
    from slam_core.config import RunParams
    from slam_core.pipeline import run_slam

    out = tmp_path_factory.mktemp("reference")
    run_slam(drive, out, RunParams(**JOB_PARAMS), progress=False)
    files = {
        p.name: sha256_file(p) for p in out.iterdir() if p.is_file() and p.name != "summary.json"
    }
    frames = {p.name: sha256_file(p) for p in sorted((out / "frames").glob("*.png"))}
    return {"files": files, "frames": frames, "summary": _stable_summary(out / "summary.json")}


def _assert_matches_reference(
    client: SlamClient, job_id: str, out: Path, reference: dict[str, Any]
) -> None:
    paths = client.download(job_id, out)
    names = {p.name for p in paths}
    assert names == set(reference["files"]) | {"summary.json", "frames.zip"}
    for name, digest in reference["files"].items():
        assert sha256_file(out / name) == digest, f"{name} differs from the uninterrupted run"
    with zipfile.ZipFile(out / "frames.zip") as zf:
        frames = {n: hashlib.sha256(zf.read(n)).hexdigest() for n in sorted(zf.namelist())}
    assert frames == reference["frames"], "the frames differ from the uninterrupted run"
    assert _stable_summary(out / "summary.json") == reference["summary"]


def _wait_for(
    client: SlamClient,
    job_id: str,
    predicate: Callable[[dict[str, Any]], bool],
    timeout: float = 120.0,
) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = client.job(job_id)
        if predicate(job):
            return job
        if job["state"] in ("failed", "canceled"):
            raise AssertionError(f"job ended {job['state']}: {job['error']}")
        time.sleep(0.02)
    raise TimeoutError(f"job {job_id}: condition not met in {timeout} s: {client.job(job_id)}")


def _chunks_at_least(n: int) -> Callable[[dict[str, Any]], bool]:
    return lambda job: int(job["chunks_done"]) >= n


def _chunk_log(redis_url: str, job_id: str) -> list[dict[str, Any]]:
    r = redis.Redis.from_url(redis_url, decode_responses=True)
    try:
        return [json.loads(x) for x in r.lrange(f"slam:job:{job_id}:chunks", 0, -1)]
    finally:
        r.close()


def _new_job(client: SlamClient, dataset: dict[str, Any], chunk_scans: int = CHUNK_SCANS) -> str:
    job = client.create_job(str(dataset["id"]), JOB_PARAMS, chunk_scans=chunk_scans)
    assert job["state"] == "queued"
    return str(job["id"])


def _slam(*args: str, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [PYTHON, "-m", "slam_cli", *args],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_submit_wait_download_with_the_cli(
    api_url: str,
    drive: Path,
    tmp_path: Path,
    reference: dict[str, Any],
    start_worker: Callable[[str], Worker],
    storage_root: Path,
) -> None:
    start_worker("cli")
    env = {k: v for k, v in os.environ.items() if not k.startswith("SLAM_")}
    common = ["--server", api_url, "--key", KEYS["alice"]]
    params = [f"--{k.replace('_', '-')}={v}" for k, v in JOB_PARAMS.items()]
    out = tmp_path / "out"
    submitted = _slam(
        "submit",
        str(drive),
        *common,
        *params,
        "--chunk-scans",
        str(CHUNK_SCANS),
        "--wait",
        "--out",
        str(out),
        "--quiet",
        env=env,
    )
    assert submitted.returncode == 0, submitted.stderr
    job_id = submitted.stdout.strip().splitlines()[-1]

    with SlamClient(api_url, KEYS["alice"]) as client:
        job = client.job(job_id)
        assert job["state"] == "succeeded"
        assert job["progress"] == 100.0
        assert job["scans_done"] == job["scans_total"] == 3000
        assert job["chunks_done"] == job["chunks_total"] == 3000 // CHUNK_SCANS
        assert job["params"]["particles"] == JOB_PARAMS["particles"]
        assert job["created_at"] <= job["started_at"] <= job["finished_at"]
        assert job["error"] is None
        assert not (storage_root / "jobs" / job_id / "checkpoints").exists()
        for name, digest in reference["files"].items():
            assert sha256_file(out / name) == digest
        artifacts = {a["name"]: a for a in client.artifacts(job_id)}
        assert artifacts["occupancy.png"]["media_type"] == "image/png"
        assert artifacts["trajectory.csv"]["media_type"].startswith("text/csv")
        assert job_id in [j["id"] for j in client.jobs("succeeded")]
        assert job_id not in [j["id"] for j in client.jobs("running")]

    # Range requests on an artefact, and the preview of the map.
    url = f"{api_url}/v1/jobs/{job_id}/artifacts/trajectory.tum"
    auth = {"Authorization": f"Bearer {KEYS['alice']}"}
    part = httpx.get(url, headers={**auth, "Range": "bytes=10-29"})
    assert part.status_code == 206
    assert part.content == (out / "trajectory.tum").read_bytes()[10:30]
    preview = httpx.get(f"{api_url}/v1/jobs/{job_id}/preview", headers=auth)
    assert preview.status_code == 200
    assert preview.content.startswith(b"\x89PNG")

    listed = _slam("jobs", *common, env=env)
    assert listed.returncode == 0 and job_id in listed.stdout
    status = _slam("status", job_id, *common, env=env)
    assert status.returncode == 0 and json.loads(status.stdout)["state"] == "succeeded"
    again = tmp_path / "again"
    downloaded = _slam("download", job_id, *common, "--out", str(again), "--quiet", env=env)
    assert downloaded.returncode == 0, downloaded.stderr
    assert sorted(p.name for p in again.iterdir()) == sorted(p.name for p in out.iterdir())
    bad_key = _slam("status", job_id, "--server", api_url, "--key", "nope", env=env)
    assert bad_key.returncode == 3 and "401" in bad_key.stderr  # the server refused the key


def test_worker_killed_mid_job_resumes_to_identical_artefacts(
    alice: SlamClient,
    drive_dataset: dict[str, Any],
    reference: dict[str, Any],
    start_worker: Callable[[str], Worker],
    tmp_path: Path,
    service_env: dict[str, str],
) -> None:
    first = start_worker("doomed")
    job_id = _new_job(alice, drive_dataset)
    running = _wait_for(alice, job_id, lambda j: j["chunks_done"] >= 3)
    assert running["state"] == "running" and 0 < running["progress"] < 100
    assert running["eta_s"] is not None and running["started_at"] is not None
    preview = httpx.get(
        f"{alice.server}/v1/jobs/{job_id}/preview",
        headers={"Authorization": f"Bearer {KEYS['alice']}"},
    )
    assert preview.status_code == 200 and preview.content.startswith(b"\x89PNG")
    rng = random.Random(7)
    for target in (3, 5, 7):
        # The task's process dies (mid-chunk or between): late ack + reject -> requeued.
        _wait_for(alice, job_id, _chunks_at_least(target))
        time.sleep(rng.uniform(0.0, 0.08))
        first.kill_pool_child()
    _wait_for(alice, job_id, lambda j: j["chunks_done"] >= 9)
    time.sleep(rng.uniform(0.0, 0.05))
    first.kill()  # the whole worker dies: its task comes back after the visibility timeout
    assert alice.job(job_id)["state"] == "running"
    start_worker("rescuer")
    job = _wait_for(alice, job_id, lambda j: j["state"] == "succeeded", timeout=180)
    assert job["scans_done"] == 3000
    _assert_matches_reference(alice, job_id, tmp_path, reference)
    steps = Counter(e["step"] for e in _chunk_log(service_env["SLAM_REDIS_URL"], job_id))
    assert all(n == 1 for n in steps.values()), steps  # no step was committed twice


def test_redis_restart_mid_job(
    alice: SlamClient,
    drive_dataset: dict[str, Any],
    reference: dict[str, Any],
    start_worker: Callable[[str], Worker],
    redis_server: RedisServer,
    tmp_path: Path,
) -> None:
    start_worker("steady")
    job_id = _new_job(alice, drive_dataset, chunk_scans=100)
    _wait_for(alice, job_id, lambda j: j["chunks_done"] >= 3)
    redis_server.restart(down_s=1.0)
    # The records survived (append-only file) and the job carries on.
    assert drive_dataset["id"] in [d["id"] for d in alice.datasets()]
    job = _wait_for(alice, job_id, lambda j: j["state"] == "succeeded", timeout=180)
    assert job["chunks_done"] == 30
    _assert_matches_reference(alice, job_id, tmp_path, reference)


def test_queued_work_survives_a_redis_restart(
    alice: SlamClient,
    drive_dataset: dict[str, Any],
    reference: dict[str, Any],
    start_worker: Callable[[str], Worker],
    redis_server: RedisServer,
    tmp_path: Path,
) -> None:
    job_id = _new_job(alice, drive_dataset)  # no worker yet: the message waits in Redis
    redis_server.restart(down_s=0.5)
    assert alice.job(job_id)["state"] == "queued"
    start_worker("late")
    _wait_for(alice, job_id, lambda j: j["state"] == "succeeded", timeout=180)
    _assert_matches_reference(alice, job_id, tmp_path, reference)


def test_two_workers_three_jobs_each_chunk_once(
    alice: SlamClient,
    drive_dataset: dict[str, Any],
    reference: dict[str, Any],
    start_worker: Callable[[str], Worker],
    service_env: dict[str, str],
    tmp_path: Path,
) -> None:
    start_worker("one")
    start_worker("two")
    job_ids = [_new_job(alice, drive_dataset) for _ in range(3)]
    for job_id in job_ids:
        _wait_for(alice, job_id, lambda j: j["state"] == "succeeded", timeout=180)
    n_steps = 3000 // CHUNK_SCANS + 2  # the chunks, texture (no images: one step), render
    workers = set()
    for job_id in job_ids:
        log = _chunk_log(service_env["SLAM_REDIS_URL"], job_id)
        assert sorted(e["step"] for e in log) == list(range(n_steps))
        workers |= {e["worker"] for e in log}
        _assert_matches_reference(alice, job_id, tmp_path / job_id, reference)
    assert len(workers) == 2  # both worker processes took part


def test_cancel_takes_effect_within_one_chunk(
    alice: SlamClient,
    drive_dataset: dict[str, Any],
    start_worker: Callable[[str], Worker],
    storage_root: Path,
) -> None:
    start_worker("canceller")
    job_id = _new_job(alice, drive_dataset, chunk_scans=100)
    at_cancel = _wait_for(alice, job_id, lambda j: j["chunks_done"] >= 2)["chunks_done"]
    answer = alice.cancel(job_id)
    assert answer["cancel_requested"] is True
    job = _wait_for_state(alice, job_id, "canceled")
    assert job["chunks_done"] <= at_cancel + 2  # the chunk running at the time, at most
    assert job["finished_at"] is not None
    assert not (storage_root / "jobs" / job_id / "checkpoints").exists()
    with pytest.raises(Exception, match="409"):
        alice.cancel(job_id)
    alice.delete_job(job_id)
    assert not (storage_root / "jobs" / job_id).exists()
    with pytest.raises(Exception, match="404"):
        alice.job(job_id)


def _wait_for_state(
    client: SlamClient, job_id: str, state: str, timeout: float = 60
) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = client.job(job_id)
        if job["state"] == state:
            return job
        time.sleep(0.05)
    raise TimeoutError(f"job {job_id} not {state}: {client.job(job_id)}")


def test_queued_job_cancels_at_once_and_other_keys_cannot_touch_it(
    alice: SlamClient, bob: SlamClient, drive_dataset: dict[str, Any]
) -> None:
    # No worker runs in this test: the job stays queued until canceled.
    job_id = _new_job(alice, drive_dataset)
    for call in (
        lambda: bob.job(job_id),
        lambda: bob.cancel(job_id),
        lambda: bob.delete_job(job_id),
    ):
        with pytest.raises(Exception, match="404"):
            call()
    with pytest.raises(Exception, match="409"):
        alice.delete_job(job_id)  # active jobs must be canceled first
    with pytest.raises(Exception, match="409"):
        alice.delete_dataset(str(drive_dataset["id"]))  # a queued job uses it
    job = alice.cancel(job_id)
    assert job["state"] == "canceled"
    alice.delete_job(job_id)


def test_bad_input_does_not_disturb_a_running_job(
    api_url: str,
    alice: SlamClient,
    drive_dataset: dict[str, Any],
    reference: dict[str, Any],
    start_worker: Callable[[str], Worker],
    tmp_path: Path,
) -> None:
    start_worker("undisturbed")
    job_id = _new_job(alice, drive_dataset, chunk_scans=100)
    _wait_for(alice, job_id, lambda j: j["chunks_done"] >= 1)
    auth = {"Authorization": f"Bearer {KEYS['alice']}"}
    bob = {"Authorization": f"Bearer {KEYS['bob']}"}
    bad = [
        httpx.post(f"{api_url}/v1/datasets", content=b"PK\x03\x04garbage", headers=auth),
        httpx.post(
            f"{api_url}/v1/jobs",
            json={"dataset_id": drive_dataset["id"], "params": {"particles": -1}},
            headers=auth,
        ),
        httpx.post(f"{api_url}/v1/jobs/{job_id}/cancel", headers=bob),
        httpx.delete(f"{api_url}/v1/jobs/{job_id}", headers=bob),
        httpx.delete(f"{api_url}/v1/datasets/{drive_dataset['id']}", headers=auth),
        httpx.get(f"{api_url}/v1/jobs/{job_id}/artifacts/..%5C..%5Cx", headers=auth),
        httpx.get(f"{api_url}/v1/jobs/{job_id}", headers={**auth, "X-Big": "a" * 50_000}),
    ]
    assert [r.status_code for r in bad] == [422, 422, 404, 404, 409, 422, 431]
    job = _wait_for(alice, job_id, lambda j: j["state"] == "succeeded", timeout=180)
    assert job["error"] is None
    _assert_matches_reference(alice, job_id, tmp_path, reference)
