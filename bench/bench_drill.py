"""The reliability drill: archive bombs against a real API, and recovery times.

    PYTHONPATH=$PWD .venv/bin/python bench/bench_drill.py [--bomb-gib 1] [--skip-recovery]

Starts redis-server, the API under uvicorn and (for recovery) Celery workers, all with the
shipped default settings except the paths, then:

1. memory: uploads each bomb (a ~1 MB tar.gz unpacking to N GiB with no newline, the same
   as ``sensor_data/lidar.csv`` beside real parameter files, an N GiB stored zip, an N GiB
   plain file with no newline, and ten tar.gz bombs at once) and prints the API process's
   peak resident memory (VmHWM) and the largest resident size seen in its children (the
   validating reader) while each ran;
2. Redis down: the latency of three calls after Redis is SIGKILLed;
3. recovery: a job's whole worker SIGKILLed mid-job, a new worker started at once; the
   seconds until the job advances again.
"""

from __future__ import annotations

import argparse
import gzip
import io
import os
import shutil
import sys
import tarfile
import tempfile
import threading
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "service"))
sys.path.insert(0, str(REPO / "tests"))

from shared_paths import REAL_PARAM  # noqa: E402
from svc_harness import (  # noqa: E402
    KEYS,
    ApiServer,
    RedisServer,
    Worker,
    process_env,
    wait_until,
)

BLOCK = 1 << 20
AUTH = {"Authorization": f"Bearer {KEYS['alice']}"}


class _Repeat(io.RawIOBase):
    """``size`` bytes of one character, read in blocks (a bomb member, never in memory)."""

    def __init__(self, size: int, byte: bytes = b"a") -> None:
        self.left, self.block = size, byte * BLOCK

    def readable(self) -> bool:
        return True

    def readinto(self, buffer: memoryview) -> int:  # type: ignore[override]
        n = min(len(buffer), self.left, BLOCK)
        buffer[:n] = self.block[:n]
        self.left -= n
        return n


def _tar_gz_bomb(path: Path, size: int, member: str, param: bool) -> None:
    with gzip.open(path, "wb", compresslevel=9) as gz, tarfile.open(fileobj=gz, mode="w|") as tf:
        if param:
            for p in sorted(REAL_PARAM.iterdir()):
                tf.add(p, f"d/param/{p.name}")
        info = tarfile.TarInfo(member)
        info.size = size
        tf.addfile(info, io.BufferedReader(_Repeat(size)))


def _stored_zip_bomb(path: Path, size: int) -> None:
    with (
        zipfile.ZipFile(path, "w", zipfile.ZIP_STORED, allowZip64=True) as zf,
        zf.open("d/big.bin", "w", force_zip64=True) as out,
    ):
        source = _Repeat(size)
        while chunk := source.read(BLOCK):
            out.write(chunk)


def _plain_no_newline(path: Path, size: int) -> None:
    with path.open("wb") as out:
        source = _Repeat(size)
        while chunk := source.read(BLOCK):
            out.write(chunk)


def _rss_kib(pid: int, field: str) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def _descendants(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        try:
            children = [
                c
                for t in Path(f"/proc/{p}/task").iterdir()
                for c in (t / "children").read_text().split()
            ]
        except OSError:
            continue
        out += [int(c) for c in children]
        todo += [int(c) for c in children]
    return out


class Sampler(threading.Thread):
    """Largest RSS of the API's children (the validating reader) while a bomb runs."""

    def __init__(self, pid: int) -> None:
        super().__init__(daemon=True)
        self.pid, self.child_peak_kib, self.stop = pid, 0, threading.Event()

    def run(self) -> None:
        while not self.stop.wait(0.05):
            for child in _descendants(self.pid):
                self.child_peak_kib = max(self.child_peak_kib, _rss_kib(child, "VmRSS"))


def _post(url: str, path: Path) -> tuple[int, str]:
    def body() -> Iterator[bytes]:
        with path.open("rb") as fh:
            while chunk := fh.read(BLOCK):
                yield chunk

    response = httpx.post(
        f"{url}/v1/datasets",
        content=body(),
        headers={**AUTH, "Content-Type": "application/octet-stream"},
        timeout=900,
    )
    return response.status_code, response.json().get("detail", "")[:110]


def memory(api: ApiServer, work: Path, gib: float) -> None:
    size = int(gib * (1 << 30))
    bombs = {
        "tar.gz, 1 member, no newline": lambda p: _tar_gz_bomb(p, size, "d/blob", False),
        "tar.gz, lidar.csv no newline": lambda p: _tar_gz_bomb(
            p, size, "d/sensor_data/lidar.csv", True
        ),
        "stored zip": lambda p: _stored_zip_bomb(p, size),
        "plain file, no newline": lambda p: _plain_no_newline(p, size),
    }
    assert api.proc is not None
    pid = api.proc.pid
    print(f"API pid {pid}: resident at start {_rss_kib(pid, 'VmRSS') / 1024:.0f} MiB")
    print(f"{'bomb':34} {'upload':>9} {'status':>6} {'API peak':>9} {'reader':>8}  detail")
    for name, build in bombs.items():
        path = work / "bomb"
        build(path)
        sampler = Sampler(pid)
        sampler.start()
        status, detail = _post(api.url, path)
        sampler.stop.set()
        sampler.join()
        peak = _rss_kib(pid, "VmHWM") / 1024
        print(
            f"{name:34} {path.stat().st_size / 2**20:7.1f}MB {status:>6} "
            f"{peak:7.0f}MB {sampler.child_peak_kib / 1024:6.0f}MB  {detail}"
        )
        path.unlink()
    path = work / "bomb"
    _tar_gz_bomb(path, size, "d/blob", False)
    sampler = Sampler(pid)
    sampler.start()
    results: list[int] = []
    threads = [
        threading.Thread(target=lambda: results.append(_post(api.url, path)[0])) for _ in range(10)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    sampler.stop.set()
    sampler.join()
    statuses = {s: results.count(s) for s in sorted(set(results))}
    print(
        f"{'10 tar.gz bombs at once':34} {path.stat().st_size / 2**20:7.1f}MB {str(statuses):>6} "
        f"{_rss_kib(pid, 'VmHWM') / 1024:7.0f}MB {sampler.child_peak_kib / 1024:6.0f}MB"
    )
    print(f"API resident after the bombs: {_rss_kib(pid, 'VmRSS') / 1024:.0f} MiB")


def redis_down(api: ApiServer, server: RedisServer) -> None:
    assert server.proc is not None
    os.killpg(server.proc.pid, 9)
    server.proc.wait(10)
    server.proc = None
    for method, path, body in (
        ("GET", "/v1/jobs", None),
        ("GET", "/v1/datasets", None),
        ("POST", "/v1/datasets/uploads", {"size": 10}),
    ):
        t = time.monotonic()
        response = httpx.request(method, f"{api.url}{path}", json=body, headers=AUTH, timeout=30)
        print(
            f"Redis down: {method} {path}: {response.status_code} "
            f"(Retry-After {response.headers.get('Retry-After')}) in {time.monotonic() - t:.2f} s"
        )
    server.start()


def recovery(api: ApiServer, env: dict[str, str], root: Path, drive: Path) -> None:
    from service.client import SlamClient

    first = Worker("first", env, root).start()
    second: Worker | None = None
    try:
        with SlamClient(api.url, KEYS["alice"]) as client:
            dataset = client.upload(drive, name="drive")
            job_id = str(client.create_job(str(dataset["id"]), {"particles": 40})["id"])
            wait_until(lambda: client.job(job_id)["chunks_done"] >= 2, 300, "two chunks")
            before = client.job(job_id)["chunks_done"]
            first.kill()
            killed = time.monotonic()
            second = Worker("second", env, root).start()
            started = time.monotonic() - killed
            wait_until(lambda: client.job(job_id)["chunks_done"] > before, 300, "progress")
            print(
                f"worker SIGKILLed mid-job: next chunk committed {time.monotonic() - killed:.1f} s "
                f"later (new worker ready after {started:.1f} s)"
            )
            job = client.wait(job_id, poll_s=0.5)
            print(f"job {job['state']}, {job['chunks_done']} chunks")
    finally:
        if second is not None:
            second.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--bomb-gib", type=float, default=1.0)
    parser.add_argument("--skip-recovery", action="store_true")
    args = parser.parse_args()
    print(f"load: {os.getloadavg()}")
    with tempfile.TemporaryDirectory(prefix="slam-drill-") as tmp:
        root = Path(tmp)
        server = RedisServer(root / "redis")
        server.start()
        env = process_env(
            server.url,
            root / "storage",
            ",".join(KEYS.values()),
            SLAM_CHUNK_SCANS="500",
            PYTHONUNBUFFERED="1",
        )
        api = ApiServer(env, root / "uvicorn.log")
        api.start()
        try:
            memory(api, root, args.bomb_gib)
            redis_down(api, server)
            if not args.skip_recovery:
                from slam_core.synth import generate_drive

                drive = root / "drive"
                generate_drive(drive, 60.0, 3)
                recovery(api, env, root, drive)
        finally:
            api.stop()
            server.stop()
            shutil.rmtree(root / "storage", ignore_errors=True)


if __name__ == "__main__":
    main()
