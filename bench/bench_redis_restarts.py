"""Redis restarted under running jobs, many times: the compose stack must finish every job.

    while IFS= read -r line; do export "${line?}"; done < <(bash scripts/docker_env.sh)
    .venv/bin/python bench/bench_redis_restarts.py --jobs 40 --restarts 4 --stuck-after 90

Builds and starts the compose stack once (the compose tests' project and settings, the
shipped recovery defaults), uploads a 30 s drive, then runs ``--jobs`` jobs one after the
other, restarting Redis (``docker compose restart redis``) up to ``--restarts`` times per job
at random moments (``--seed``). Prints each job's seconds from creation to success and its
restarts, and how many steps the sweeper re-sent as lost from the broker. A job whose
progress stands still for ``--stuck-after`` s is reported as stuck, with the stack's logs,
its record and the broker's keys written to ``--out``, and the run stops there (exit 1).
Session 15 found kombu's pop-then-record gap with it: 1 of 17 jobs stopped before the
sweeper's "lost" rule.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "compose"))

from compose_harness import DRIVE_SECONDS, JOB_PARAMS, Stack, new_stack  # noqa: E402

from slam_core.synth import generate_drive  # noqa: E402

LOST = "lost from the broker"


def _job(stack: Stack, job_id: str) -> dict[str, Any] | None:
    try:
        return stack.client.job(job_id)
    except Exception:  # noqa: BLE001 - the API may be reconnecting to Redis
        return None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=20)
    parser.add_argument("--restarts", type=int, default=4, help="at most, per job")
    parser.add_argument("--stuck-after", type=float, default=90.0, help="s without progress")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path(tempfile.gettempdir()) / "restarts")
    args = parser.parse_args(argv)
    rng = random.Random(args.seed)
    stack = new_stack()
    stack.compose("down", "-v", "--remove-orphans", check=False)
    stuck = False
    try:
        stack.build()
        stack.wait_healthy()
        with tempfile.TemporaryDirectory() as tmp:
            drive = Path(tmp) / "drive"
            generate_drive(drive, DRIVE_SECONDS, seed=21)
            dataset = stack.client.upload(drive)
        for k in range(args.jobs):
            job_id = str(stack.client.create_job(str(dataset["id"]), JOB_PARAMS)["id"])
            began = time.monotonic()
            seen: tuple[Any, ...] = ()
            moved = began
            restarts = 0
            while True:
                job = _job(stack, job_id)
                if job is not None and job["state"] == "succeeded":
                    break
                if job is not None and (job["chunks_done"], job["progress"]) != seen:
                    seen, moved = (job["chunks_done"], job["progress"]), time.monotonic()
                if time.monotonic() - moved > args.stuck_after:
                    stuck = True
                    break
                if restarts < args.restarts:
                    time.sleep(rng.uniform(0.0, 1.5))
                    stack.compose("restart", "redis")
                    restarts += 1
                else:
                    time.sleep(0.5)
            took = time.monotonic() - began
            print(f"job {k}: {'STUCK' if stuck else 'ok'} {took:.1f} s, {restarts} restarts",
                  flush=True)  # fmt: skip
            if stuck:
                args.out.mkdir(parents=True, exist_ok=True)
                logs = stack.compose("logs", "--no-color", "--timestamps", check=False)
                (args.out / "stack.log").write_text(logs)
                (args.out / "job.json").write_text(json.dumps(_job(stack, job_id), indent=1))
                (args.out / "broker.txt").write_text(
                    stack.redis("--raw", "KEYS", "*") + stack.redis("--raw", "HGETALL", "unacked")
                )
                print(f"logs, record and broker keys in {args.out}")
                break
        worker_logs = stack.compose("logs", "--no-color", "worker", check=False)
        print(f"steps re-sent as {LOST}: {worker_logs.count(LOST)}")
    finally:
        stack.compose("down", "-v", "--remove-orphans", check=False, timeout=300)
        stack.client.close()
    return 1 if stuck else 0


if __name__ == "__main__":
    sys.exit(main())
