"""Real processes for the service tests: redis-server, uvicorn, Celery workers.

Each runs in its own session (process group) so a test can SIGKILL a worker with its
pool children, and every process is stopped by the fixture that started it.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import httpx
import redis

REPO = Path(__file__).resolve().parents[2]

KEYS = {"alice": "key-alice-0123456789", "bob": "key-bob-0123456789", "fuzz": "key-fuzz-0123"}
# Small jobs: few particles, short chunks, so a job has many chunks and takes seconds.
JOB_PARAMS = {"particles": 40, "seed": 5}
CHUNK_SCANS = 200
PYTHON = sys.executable


_STARTED: list[subprocess.Popen[bytes]] = []


def _kill_leftovers() -> None:
    """Last resort when the test run is cut short: no server outlives pytest."""
    for proc in _STARTED:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)


atexit.register(_kill_leftovers)


def _spawn(
    args: list[str], log: Path, env: dict[str, str] | None = None
) -> subprocess.Popen[bytes]:
    with log.open("ab") as out:
        proc = subprocess.Popen(
            args,
            cwd=REPO,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    _STARTED.append(proc)
    return proc


def process_env(redis_url: str, storage_root: Path, keys: str, **extra: str) -> dict[str, str]:
    """This process's environment without its ``SLAM_`` settings, plus a service's: the
    Redis URL, the storage root, the API keys (comma-separated) and ``extra`` ones."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("SLAM_")}
    env.update(SLAM_REDIS_URL=redis_url, SLAM_STORAGE_ROOT=str(storage_root), SLAM_API_KEYS=keys)
    env.update(extra)
    return env


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_until(
    predicate: Callable[[], bool], timeout: float, what: str, interval: float = 0.05
) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(interval)
    raise TimeoutError(f"timed out after {timeout} s waiting for {what}")


def _stop(proc: subprocess.Popen[bytes], sig: int = signal.SIGTERM, timeout: float = 15) -> None:
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, sig)
    except ProcessLookupError:
        return
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)


class RedisServer:
    """redis-server on a free port with its append-only file in ``folder``."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.port = free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.proc: subprocess.Popen[bytes] | None = None
        folder.mkdir(parents=True, exist_ok=True)

    def start(self) -> None:
        self.proc = _spawn(
            [
                "redis-server",
                "--port",
                str(self.port),
                "--bind",
                "127.0.0.1",
                "--appendonly",
                "yes",
                "--appendfsync",
                "always",
                "--dir",
                str(self.folder),
                "--save",
                "",
                "--daemonize",
                "no",
            ],
            (self.folder / "redis.log"),
            None,
        )
        client = redis.Redis.from_url(self.url)

        def up() -> bool:
            try:
                return bool(client.ping())
            except redis.RedisError:
                return False

        wait_until(up, 15, "redis-server")
        client.close()

    def stop(self) -> None:
        if self.proc is not None:
            _stop(self.proc)
            self.proc = None

    def restart(self, down_s: float = 1.0) -> None:
        self.stop()
        time.sleep(down_s)
        self.start()


class ApiServer:
    """The app under uvicorn (h11, so the request head is size-limited) on a free port."""

    def __init__(self, env: dict[str, str], log_path: Path) -> None:
        self.env = env
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log_path = log_path
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        self.proc = _spawn(
            [
                PYTHON,
                "-m",
                "uvicorn",
                "service.main:create_app",
                "--factory",
                "--host",
                "127.0.0.1",
                "--port",
                str(self.port),
                "--http",
                "h11",
                "--h11-max-incomplete-event-size",
                str(1 << 20),
                "--log-level",
                "warning",
            ],
            self.log_path,
            self.env,
        )

        def up() -> bool:
            assert self.proc is not None
            if self.proc.poll() is not None:
                raise RuntimeError(f"uvicorn exited; see {self.log_path}")
            try:
                return httpx.get(f"{self.url}/healthz", timeout=1).status_code == 200
            except httpx.HTTPError:
                return False

        wait_until(up, 30, "uvicorn")

    def stop(self) -> None:
        if self.proc is not None:
            _stop(self.proc)
            self.proc = None


class Worker:
    """One ``celery worker`` (prefork, one pool process) in its own process group."""

    def __init__(self, name: str, env: dict[str, str], log_dir: Path) -> None:
        self.name = name
        self.env = env
        self.log_path = log_dir / f"worker-{name}.log"
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> Worker:
        self.proc = _spawn(
            [
                PYTHON,
                "-m",
                "celery",
                "-A",
                "worker.app",
                "worker",
                "--pool",
                "prefork",
                "--concurrency",
                "1",
                "-n",
                f"{self.name}@%h",
                "-Q",
                self.env.get("SLAM_QUEUE_NAME", "slam"),
                "--without-gossip",
                "--without-mingle",
                "--without-heartbeat",
                "--loglevel",
                "INFO",
            ],
            self.log_path,
            self.env,
        )
        wait_until(lambda: "ready." in self.log_path.read_text(errors="replace"), 60, self.name)
        return self

    def pool_children(self) -> list[int]:
        """Pids of the worker's pool processes (children of the main process)."""
        if self.proc is None:
            return []
        try:
            text = Path(f"/proc/{self.proc.pid}/task/{self.proc.pid}/children").read_text()
        except OSError:
            return []
        return [int(p) for p in text.split()]

    def kill_pool_child(self) -> int:
        """SIGKILL the pool process running the task: the main process sees a lost worker."""
        children = self.pool_children()
        assert children, "worker has no pool process"
        os.kill(children[0], signal.SIGKILL)
        return children[0]

    def kill(self) -> None:
        """SIGKILL the whole worker, main process and pool, at once."""
        if self.proc is not None and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)
        self.proc = None

    def stop(self) -> None:
        if self.proc is not None:
            _stop(self.proc, signal.SIGTERM, timeout=20)
            self.proc = None
