"""The whole service end to end: Redis, the API and N Celery workers as real processes.

    .venv/bin/python bench/bench_service.py [--duration 300] [--seed 3] [--drive DIR]
        [--workers 1 2] [--reference-seconds 120]

Generates a drive with stereo at about 1 Hz (or takes ``--drive``), starts redis-server,
uvicorn and the workers (no Docker), uploads the drive, runs the default job, downloads the
artefacts, and prints the upload, queue, per-stage and total times for each worker count.
Then the seed paper's method in plain numpy (``bench/paper_reference.py``: 50 particles,
1 m cells, every 5th scan, written both as the paper's loops and as a vectorized rewrite)
on the first ``--reference-seconds`` of the same drive, as the ratio anchors
(particle-scans per second of the job's SLAM stage and filter over the reference's).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

from service.client import SlamClient

REPO = Path(__file__).resolve().parents[1]
KEY = "bench-key-0123456789"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Stack:
    """redis-server, uvicorn and workers under one folder; all stopped by ``close``."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.procs: list[subprocess.Popen[bytes]] = []
        port = free_port()
        self.redis_url = f"redis://127.0.0.1:{port}/0"
        self.api_url = f"http://127.0.0.1:{free_port()}"
        self.env = {k: v for k, v in os.environ.items() if not k.startswith("SLAM_")}
        self.env.update(
            SLAM_REDIS_URL=self.redis_url,
            SLAM_STORAGE_ROOT=str(root / "storage"),
            SLAM_API_KEYS=KEY,
            PYTHONPATH=str(REPO),
        )
        self._spawn(["redis-server", "--port", str(port), "--save", "", "--dir", str(root)])
        self._wait(lambda: subprocess.run(["redis-cli", "-p", str(port), "ping"],
                                          capture_output=True).returncode == 0)  # fmt: skip
        api_port = self.api_url.rsplit(":", 1)[1]
        self._spawn([sys.executable, "-m", "uvicorn", "service.main:create_app", "--factory",
                     "--port", api_port, "--log-level", "warning"])  # fmt: skip
        self._wait(self._api_up)
        self.workers: list[subprocess.Popen[bytes]] = []

    def _spawn(self, args: list[str], log: str = "stack.log") -> subprocess.Popen[bytes]:
        with (self.root / log).open("ab") as out:
            proc = subprocess.Popen(args, cwd=REPO, env=self.env, stdout=out,
                                    stderr=subprocess.STDOUT, start_new_session=True)  # fmt: skip
        self.procs.append(proc)
        return proc

    def _api_up(self) -> bool:
        try:
            return httpx.get(f"{self.api_url}/healthz", timeout=1).status_code == 200
        except httpx.HTTPError:
            return False

    @staticmethod
    def _wait(ready: Any, timeout: float = 60) -> None:
        deadline = time.monotonic() + timeout
        while not ready():
            if time.monotonic() > deadline:
                raise TimeoutError("the stack did not come up")
            time.sleep(0.1)

    def start_workers(self, n: int) -> None:
        for i in range(len(self.workers), len(self.workers) + n):
            log = f"worker-{i}.log"
            self.workers.append(
                self._spawn(
                    [
                        sys.executable,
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
                        f"w{i}@%h",
                        "-Q",
                        "slam",
                        "--loglevel",
                        "INFO",
                    ],
                    log,
                )  # fmt: skip
            )
            self._wait(lambda log=log: "ready." in (self.root / log).read_text(errors="ignore"))

    def peak_memory_mb(self) -> list[float]:
        """Peak resident memory (VmHWM) of every process of each worker (Celery's parent
        and its pool child), in MB: read before the workers stop."""
        groups = {proc.pid for proc in self.workers}
        peaks = []
        for stat in Path("/proc").glob("[0-9]*/stat"):
            try:
                fields = stat.read_text().rsplit(")", 1)[1].split()
                if int(fields[2]) in groups:  # the process group: one per worker session
                    status = (stat.parent / "status").read_text()
                    kb = next(x for x in status.splitlines() if x.startswith("VmHWM"))
                    peaks.append(int(kb.split()[1]) / 1024)
            except (OSError, StopIteration, IndexError, ValueError):
                continue  # a process that ended meanwhile
        return sorted(peaks, reverse=True)

    def stop_workers(self) -> None:
        for proc in self.workers:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(30)
        self.workers = []

    def close(self) -> None:
        for proc in reversed(self.procs):
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
                try:
                    proc.wait(20)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)


def _seconds(a: str, b: str) -> float:
    from datetime import datetime

    return (datetime.fromisoformat(b) - datetime.fromisoformat(a)).total_seconds()


def run_job(client: SlamClient, dataset_id: str, out: Path) -> dict[str, Any]:
    """The default job: stage wall times from polling, the record's times, the download."""
    job = client.create_job(dataset_id, {})
    stage_start: dict[str, float] = {}
    began = time.monotonic()
    while job["state"] not in ("succeeded", "failed", "canceled"):
        if job["stage"] and job["stage"] not in stage_start:
            stage_start[job["stage"]] = time.monotonic()
        time.sleep(0.2)
        job = client.job(job["id"])
    ended = time.monotonic()
    if job["state"] != "succeeded":
        raise RuntimeError(f"job {job['id']} {job['state']}: {job['error']}")
    names = list(stage_start)
    walls = {
        s: (stage_start[names[i + 1]] if i + 1 < len(names) else ended) - stage_start[s]
        for i, s in enumerate(names)
    }
    t0 = time.monotonic()
    client.download(job["id"], out)
    summary = json.loads((out / "summary.json").read_text())
    return {
        "queue_s": _seconds(job["created_at"], job["started_at"]),
        "total_s": _seconds(job["created_at"], job["finished_at"]),
        "poll_total_s": ended - began,
        "stage_wall_s": walls,
        "download_s": time.monotonic() - t0,
        "timings": summary["timings_s"],
        "scans": summary["scans_processed"],
        "particles": summary["params"]["particles"],
        "pairs": summary.get("texture", {}).get("pairs"),
        "trajectory_rmse": summary.get("trajectory_error", {}).get("slam", {}).get("aligned", {}),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--duration", type=float, default=300.0)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--drive", type=Path, help="a generated drive with stereo to reuse")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--reference-seconds", type=float, default=120.0)
    args = parser.parse_args()
    from paper_reference import anchor_line, ratios, run_anchors  # beside this script

    from slam_core.io.dataset import open_dataset
    from slam_core.synth import SynthConfig, generate_drive

    drive = args.drive or Path(f"/tmp/bench-service-drive-{args.duration:.0f}-{args.seed}")
    if not (drive / "ground_truth.tum").is_file():
        began = time.perf_counter()
        generate_drive(drive, args.duration, args.seed, config=SynthConfig(stereo_images=True))
        print(f"generated {drive} in {time.perf_counter() - began:.0f} s", flush=True)
    results: dict[int, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory(prefix="bench-service-") as tmp:
        stack = Stack(Path(tmp))
        try:
            with SlamClient(stack.api_url, KEY) as client:
                t0 = time.perf_counter()
                dataset = client.upload(drive, name=drive.name)
                upload_s = time.perf_counter() - t0
                print(f"upload: {upload_s:.1f} s ({drive})", flush=True)
                for n in args.workers:
                    stack.start_workers(n)
                    r = run_job(client, str(dataset["id"]), Path(tmp) / f"out-{n}")
                    r["peak_mb"] = stack.peak_memory_mb()
                    stack.stop_workers()
                    _report(n, r)
                    results[n] = r
        finally:
            stack.close()
    refs = run_anchors(open_dataset(drive), args.reference_seconds)
    print(
        f"paper method, plain numpy, 50 particles, first {args.reference_seconds:.0f} s: "
        f"{anchor_line(refs)}",
        flush=True,
    )
    for n, r in results.items():
        rate = r["scans"] * r["particles"]
        print(
            f"  {n} worker(s): SLAM stage {ratios(rate / r['stage_wall_s']['slam'], refs)}; "
            f"filter {ratios(rate / r['timings']['engine'], refs)}"
        )
    print(f"load: {Path('/proc/loadavg').read_text().split()[:3]}")


def load() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def _report(n: int, r: dict[str, Any]) -> None:
    t = r["timings"]
    walls = ", ".join(f"{k} {v:.1f} s" for k, v in r["stage_wall_s"].items())
    print(f"== {n} worker(s): {r['scans']} scans, {r['pairs']} stereo pairs", flush=True)
    print(f"   queue {r['queue_s']:.1f} s; stages (wall): {walls}")
    print(
        f"   total (upload finished -> artefacts ready) {r['total_s']:.1f} s; "
        f"download {r['download_s']:.1f} s"
    )
    peaks = ", ".join(f"{mb:.0f}" for mb in r["peak_mb"])
    print(f"   peak memory (VmHWM) of the worker processes: {peaks} MB; load {load()}")
    figures = ", ".join(f"{k} {v:.1f}" for k, v in t.items() if isinstance(v, float))
    print(f"   summary timings_s: {figures}")
    engine = t.get("engine") or 0.0
    if engine:
        print(
            f"   filter: {r['scans'] / engine:.0f} scans/s, "
            f"{r['scans'] * r['particles'] / engine:.0f} particle-scans/s"
        )


if __name__ == "__main__":
    main()
