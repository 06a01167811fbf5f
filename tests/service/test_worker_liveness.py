"""The worker's liveness file (worker/liveness.py), which the compose healthcheck reads.

Real worker processes: the file keeps beating while a step runs in the pool child, stops
while the main process hangs (SIGSTOP) or the broker is down (removed, back once Redis
is), is removed when the worker stops and goes stale when it is killed. The compose
file's own check command is run against it.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from datetime import datetime
from pathlib import Path
from typing import Any

import pytest
import yaml
from svc_harness import JOB_PARAMS, REPO, RedisServer, Worker, wait_until

from service.client import SlamClient

INTERVAL_S = 0.25
# Enough particles that the one slam step takes seconds, far longer than an interval.
LONG_STEP = {**JOB_PARAMS, "particles": 1500}


def _worker(name: str, env: dict[str, str], root: Path, path: Path) -> Worker:
    liveness = {"SLAM_LIVENESS_FILE": str(path), "SLAM_LIVENESS_INTERVAL_S": str(INTERVAL_S)}
    return Worker(name, {**env, **liveness}, root).start()


def _mtime(path: Path) -> float | None:
    try:
        return path.stat().st_mtime
    except FileNotFoundError:
        return None


def _beats(path: Path, seconds: float) -> list[float]:
    """The file's distinct modification times seen while watching it for ``seconds``."""
    seen: list[float] = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        mtime = _mtime(path)
        if mtime is not None and (not seen or mtime != seen[-1]):
            seen.append(mtime)
        time.sleep(0.02)
    return seen


def _compose_check(path: Path) -> int:
    """Exit status of the worker's healthcheck in docker-compose.yml, run on ``path``."""
    compose = yaml.safe_load((REPO / "docker-compose.yml").read_text())
    kind, command = compose["services"]["worker"]["healthcheck"]["test"]
    assert kind == "CMD-SHELL"
    env = {"PATH": os.environ["PATH"], "SLAM_LIVENESS_FILE": str(path)}
    return subprocess.run(["sh", "-c", command.replace("$$", "$")], env=env).returncode


def _watch_job(client: SlamClient, job_id: str, path: Path) -> list[float]:
    """Beats seen until the job ends."""
    beats: list[float] = []
    deadline = time.monotonic() + 300
    while client.job(job_id)["state"] not in ("succeeded", "failed", "canceled"):
        assert time.monotonic() < deadline, "job did not end in 300 s"
        beats += [b for b in _beats(path, 0.5) if not beats or b > beats[-1]]
    return beats


def test_beats_through_a_long_step_stops_while_hung_and_goes_with_the_worker(
    service_env: dict[str, str],
    service_root: Path,
    alice: SlamClient,
    drive_dataset: dict[str, Any],
    tmp_path: Path,
) -> None:
    path = tmp_path / "alive"
    worker = _worker("alive", service_env, service_root, path)
    try:
        wait_until(path.exists, 10, "the liveness file")
        assert _compose_check(path) == 0
        # One slam step over the whole drive: a task that runs for seconds in the pool child.
        job = alice.create_job(str(drive_dataset["id"]), LONG_STEP, chunk_scans=20_000)
        beats = _watch_job(alice, str(job["id"]), path)
        steps = alice.log(str(job["id"]), limit=500)["data"]
        longest = max(steps, key=lambda e: e["seconds"])
        end = datetime.fromisoformat(longest["at"]).timestamp()
        start = end - longest["seconds"]
        assert longest["seconds"] > 8 * INTERVAL_S, longest
        during = [b for b in beats if start <= b <= end]
        gaps = [b - a for a, b in zip([start, *during], [*during, end], strict=True)]
        assert max(gaps) < 4 * INTERVAL_S, (longest, during)

        assert worker.proc is not None
        os.kill(worker.proc.pid, signal.SIGSTOP)  # the main process hangs; the pool is idle
        try:
            time.sleep(INTERVAL_S)  # a beat under way lands
            assert len(_beats(path, 6 * INTERVAL_S)) == 1, "beating while the main process hangs"
        finally:
            os.kill(worker.proc.pid, signal.SIGCONT)
        assert len(_beats(path, 4 * INTERVAL_S)) >= 3, "no beats after SIGCONT"

        worker.stop()  # warm shutdown: the file goes
        assert not path.exists()
        assert _compose_check(path) != 0
    finally:
        worker.stop()


def test_file_goes_while_redis_is_down_and_goes_stale_when_the_worker_is_killed(
    service_env: dict[str, str], service_root: Path, redis_server: RedisServer, tmp_path: Path
) -> None:
    path = tmp_path / "alive"
    worker = _worker("alive-redis", service_env, service_root, path)
    try:
        wait_until(path.exists, 10, "the liveness file")
        redis_server.stop()
        try:
            wait_until(lambda: not path.exists(), 15, "the file to go with the broker")
            assert not _beats(path, 4 * INTERVAL_S), "beating without a broker"
        finally:
            redis_server.start()
        wait_until(path.exists, 60, "the file to come back with the broker")
        assert len(_beats(path, 4 * INTERVAL_S)) >= 3

        worker.kill()  # SIGKILL: nothing removes the file, it stops changing
        mtime = _mtime(path)
        assert mtime is not None
        assert _beats(path, 4 * INTERVAL_S) == [mtime]
        assert _compose_check(path) == 0  # fresh still; the check reads the age:
        os.utime(path, (mtime - 31, mtime - 31))
        assert _compose_check(path) != 0
    finally:
        worker.stop()


@pytest.mark.parametrize(("age_s", "healthy"), [(0, True), (25, True), (35, False)])
def test_compose_check_reads_the_age(tmp_path: Path, age_s: float, healthy: bool) -> None:
    path = tmp_path / "alive"
    path.touch()
    now = time.time()
    os.utime(path, (now - age_s, now - age_s))
    assert (_compose_check(path) == 0) is healthy
