"""Helpers of the compose tests: the stack handle and the jobs' parameters.

Needs a Docker engine with Compose v2. Outside CI a missing engine skips these tests; in CI
(CI=true) it fails them. ``scripts/docker_env.sh`` sets the engine up on these machines and
``scripts/test.sh`` runs it when CI=true or SLAM_COMPOSE_TESTS=1.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from service.client import SlamClient

REPO = Path(__file__).resolve().parents[2]
API_KEY = "compose-test-key"
PROJECT = "slamcompose"
JOB_PARAMS: dict[str, Any] = {"particles": 40, "seed": 11}
CHUNK_SCANS = 250
DRIVE_SECONDS = 30.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def docker_ready() -> str | None:
    if shutil.which("docker") is None:
        return "docker client not installed"
    if subprocess.run(["docker", "info"], capture_output=True).returncode != 0:
        return "docker engine not running"
    if subprocess.run(["docker", "compose", "version"], capture_output=True).returncode != 0:
        return "docker compose v2 not installed"
    return None


@dataclass
class Stack:
    """A running compose project and a client for its API."""

    env: dict[str, str]
    url: str
    client: SlamClient

    def compose(self, *args: str, check: bool = True, timeout: float = 900) -> str:
        proc = subprocess.run(
            ["docker", "compose", "-p", PROJECT, *args],
            cwd=REPO,
            env=self.env,
            capture_output=True,
            text=True,
            timeout=timeout,
        )
        if check and proc.returncode != 0:
            raise AssertionError(f"docker compose {' '.join(args)} failed:\n{proc.stderr[-3000:]}")
        return proc.stdout

    def build(self) -> None:
        """Build the project's images with ``scripts/compose_build.sh`` (which deletes the
        ones a build replaced, as the demo does)."""
        proc = subprocess.run(
            ["bash", "scripts/compose_build.sh", "-p", PROJECT],
            cwd=REPO,
            env=self.env,
            capture_output=True,
            text=True,
            timeout=1800,
        )
        if proc.returncode != 0:
            raise AssertionError(f"compose_build.sh failed:\n{proc.stderr[-3000:]}")

    def redis(self, *args: str) -> str:
        return self.compose("exec", "-T", "redis", "redis-cli", *args)

    def chunk_log(self, job_id: str) -> list[dict[str, Any]]:
        out = self.redis("--raw", "LRANGE", f"slam:job:{job_id}:chunks", "0", "-1")
        return [json.loads(line) for line in out.splitlines() if line.strip()]

    def wait_healthy(self, timeout: float = 300) -> None:
        self.compose("up", "-d", "--wait", "--wait-timeout", str(int(timeout)))

    def wait_api(self, timeout: float = 120) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                import httpx

                if httpx.get(self.url + "/readyz", timeout=3).status_code == 200:
                    return
            except Exception:  # noqa: BLE001 - any failure means not ready yet
                pass
            time.sleep(1)
        raise TimeoutError("API did not become ready")


def new_stack() -> Stack:
    """The compose project on a free port with this environment, the test key and chunk
    size; recovery settings are the shipped defaults (a killed worker's job must come back
    within a minute with them: no shortened timeouts here). Not started."""
    port = free_port()
    env = dict(os.environ)
    env.update(
        SLAM_PORT=str(port),
        SLAM_BIND="127.0.0.1",
        SLAM_API_KEYS=API_KEY,
        SLAM_CHUNK_SCANS=str(CHUNK_SCANS),
        COMPOSE_PROJECT_NAME=PROJECT,
    )
    url = f"http://127.0.0.1:{port}"
    return Stack(env=env, url=url, client=SlamClient(url, API_KEY))
