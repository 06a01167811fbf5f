"""How right the job ETA is: a stereo drive run as a chunked job (the worker's step
functions, in this process, against a real Redis), the ETA after every step compared with
the time the job then actually still took.

    .venv/bin/python bench/bench_eta.py --duration 120

Prints one line per step (stage, elapsed, ETA, actual remaining, error) and the worst
error over the steps after the first 10 % of the job's time (target: within +-25 %).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "service"))

from svc_harness import RedisServer  # noqa: E402

from service.ingest import validate_dataset  # noqa: E402
from service.jobs_store import JobStore, redis_client  # noqa: E402
from service.params import effective_params, expected_updates, stage_weights  # noqa: E402
from service.queue import TaskQueue  # noqa: E402
from service.settings import Settings  # noqa: E402
from service.storage import Storage  # noqa: E402
from slam_core.config import RunParams  # noqa: E402
from worker.runner import WorkerContext, advance_job  # noqa: E402


class LocalQueue(TaskQueue):
    """Keeps the next step instead of sending it: the loop below runs it at once."""

    def __init__(self) -> None:
        self.sent: list[tuple[str, str, int]] = []

    def send_step(self, stage: str, job_id: str, step: int, countdown: float | None = None) -> None:
        self.sent.append((stage, job_id, step))

    def send_webhook(self, job_id: str, attempt: int = 1, countdown: float | None = None) -> None:
        pass


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--duration", type=float, default=120.0, help="drive seconds")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--chunk-scans", type=int, default=2000)
    parser.add_argument("--drive", type=Path, default=None, help="reuse a generated drive")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench-eta-"))
    drive = args.drive
    if drive is None or not drive.is_dir():
        from slam_core.synth import SynthConfig, generate_drive

        drive = args.drive or work / "drive"
        began = time.perf_counter()
        generate_drive(drive, args.duration, args.seed, config=SynthConfig(stereo_images=True))
        print(f"generated {drive} in {time.perf_counter() - began:.0f} s", flush=True)
    redis_server = RedisServer(work / "redis")
    redis_server.start()
    try:
        settings = Settings(redis_url=redis_server.url, storage_root=work / "storage")
        storage = Storage(settings.storage_root)
        storage.ensure_layout()
        queue = LocalQueue()
        ctx = WorkerContext(settings, storage, JobStore(redis_client(settings.redis_url)), queue)
        shutil.copytree(drive, storage.dataset_data("ds_bench"))
        facts = validate_dataset(str(drive))  # what ingest records, the profile included
        effective = effective_params(RunParams(), facts)
        job = ctx.jobs.create(
            owner="bench", dataset_id="ds_bench", params=effective, chunk_scans=args.chunk_scans,
            stage_weights=stage_weights(RunParams.model_validate(effective), facts),
        )  # fmt: skip
        run = RunParams.model_validate(effective)
        print(f"scans {facts['scans']}, expected updates "
              f"{expected_updates(run, facts, run.processed_scans(facts['scans']))}, "
              f"stereo pairs {facts['images']}, stage weights {job['stage_weights']}",
              flush=True)  # fmt: skip
        t0 = time.perf_counter()
        marks: list[tuple[float, dict[str, Any]]] = []
        queue.sent.append(("slam", job["id"], 0))
        done = 0  # every step sent is run in the order sent (a fan-out sends several at once)
        while done < len(queue.sent):
            stage, _, step = queue.sent[done]
            done += 1
            advance_job(ctx, job["id"], step, expected_stage=stage)
            record = ctx.jobs.get(job["id"])
            assert record is not None
            marks.append((time.perf_counter() - t0, record))
            if record["state"] != "running":
                break
        total = time.perf_counter() - t0
        assert record["state"] == "succeeded", record
        print(f"job took {total:.1f} s: " + ", ".join(
            f"{k} {v:.1f} s" for k, v in record["stage_seconds"].items()))  # fmt: skip
        print(f"{'step':>4} {'stage':<8} {'elapsed':>8} {'eta':>8} {'actual':>8} {'error':>7}")
        worst = 0.0
        for i, (elapsed, rec) in enumerate(marks[:-1]):
            actual = total - elapsed
            eta = rec.get("eta_s")
            error = (eta - actual) / actual if eta is not None and actual > 0 else None
            counted = elapsed >= 0.1 * total and error is not None
            if counted:
                worst = max(worst, abs(error))
            shown = f"{100 * error:+6.1f}%" if error is not None else "   n/a"
            eta_text = f"{eta:8.1f}" if eta is not None else f"{'n/a':>8}"
            note = "" if counted else "  (first 10 %)"
            print(f"{i:>4} {rec['stage']:<8} {elapsed:8.1f} {eta_text} {actual:8.1f} {shown}{note}")
        verdict = "meets" if worst <= 0.25 else "MISSES"
        print(f"worst ETA error after the first 10 % of the job: {100 * worst:.1f} % "
              f"-> {verdict} the +-25 % target")  # fmt: skip
    finally:
        redis_server.stop()
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
