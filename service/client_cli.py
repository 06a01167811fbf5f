"""``slam submit``, ``slam jobs``, ``slam status`` and ``slam download``: the service client.

``add_client_commands(subparsers)`` adds them to the ``slam`` command line. Server and key
come from ``--server`` / ``--key`` or the environment (``SLAM_SERVER``, ``SLAM_API_KEY``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

import httpx
from tqdm import tqdm

from service.client import ApiError, SlamClient, Unreachable, describe
from slam_core.cli import EPILOG, add_model_arguments, add_params_file_option, model_from_args
from slam_core.config import RunParams
from slam_core.errors import SlamError

EXIT_BAD_INPUT, EXIT_UNREACHABLE, EXIT_JOB_FAILED = 2, 3, 4


class UsageError(SlamError):
    """A client option is missing or wrong (exit 2)."""


def _connection_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("server")
    group.add_argument(
        "--server",
        metavar="URL",
        default=os.environ.get("SLAM_SERVER", "http://127.0.0.1:8000"),
        help="service URL (env SLAM_SERVER; default %(default)s)",
    )
    group.add_argument(
        "--key", metavar="KEY", default=os.environ.get("SLAM_API_KEY"),
        help="API key (env SLAM_API_KEY)",
    )  # fmt: skip
    group.add_argument(
        "--retries", metavar="N", type=int, default=5,
        help="retries of a call on a broken connection or a 5xx answer (default %(default)s)",
    )  # fmt: skip
    group.add_argument(
        "--retry-budget", metavar="SECONDS", type=float, default=30.0,
        help="at most this long waiting between retries of one call (default %(default)s)",
    )  # fmt: skip


def _client(args: argparse.Namespace) -> SlamClient:
    if not args.key:
        raise UsageError("no API key: give --key KEY or set SLAM_API_KEY")
    if not args.server.startswith(("http://", "https://")):
        raise UsageError(f"--server {args.server!r}: give a URL such as http://127.0.0.1:8000")

    def told(problem: str, attempt: int, delay: float) -> None:
        print(
            f"slam {args.command}: {args.server}: {problem}; retry {attempt}/{args.retries} "
            f"in {delay:.1f} s",
            file=sys.stderr,
        )

    return SlamClient(
        args.server,
        args.key,
        retries=max(0, args.retries),
        retry_budget_s=args.retry_budget,
        on_retry=told,
    )


def _bytes_bar(desc: str, quiet: bool) -> tuple[tqdm[Any], Any]:
    bar: tqdm[Any] = tqdm(total=0, unit="B", unit_scale=True, desc=desc, disable=quiet)

    def update(done: int, total: int) -> None:
        bar.total = total
        bar.n = done
        bar.refresh()

    return bar, update


def _follow(client: SlamClient, job_id: str, quiet: bool) -> dict[str, Any]:
    with tqdm(total=100.0, unit="%", desc=f"job {job_id}", disable=quiet) as bar:

        def update(job: dict[str, Any]) -> None:
            bar.n = float(job["progress"])
            eta = job.get("eta_s")
            bar.set_postfix_str(
                f"{job['state']} {job['stage'] or ''} scans {job['scans_done']}/"
                f"{job['scans_total'] or '?'}" + (f" eta {eta:.0f}s" if eta else "")
            )

        return client.wait(job_id, progress=update)


def _download(client: SlamClient, job_id: str, out: Path, quiet: bool) -> list[Path]:
    bar, update = _bytes_bar("download", quiet)
    with bar:
        return client.download(job_id, out, progress=update)


def cmd_submit(args: argparse.Namespace) -> int:
    params = model_from_args(RunParams, args).model_dump(mode="json", exclude_defaults=True)
    if not Path(args.dataset).exists():
        raise UsageError(f"{args.dataset}: no such file or folder")
    with _client(args) as client:
        bar, update = _bytes_bar("upload", args.quiet)
        with bar:
            dataset = client.upload(Path(args.dataset), name=args.name, progress=update)
        job = client.create_job(
            dataset["id"], params, chunk_scans=args.chunk_scans, webhook_url=args.webhook_url
        )
        print(f"dataset {dataset['id']}  job {job['id']}", file=sys.stderr)
        if not args.wait:
            print(job["id"])
            return 0
        job = _follow(client, job["id"], args.quiet)
        if job["state"] != "succeeded":
            print(f"job {job['id']} {job['state']}: {job.get('error') or ''}", file=sys.stderr)
            return EXIT_JOB_FAILED
        if args.out:
            paths = _download(client, job["id"], Path(args.out), args.quiet)
            print(f"{len(paths)} artefacts in {args.out}", file=sys.stderr)
        print(job["id"])
    return 0


def cmd_jobs(args: argparse.Namespace) -> int:
    with _client(args) as client:
        jobs = client.jobs(args.state)
    if args.json:
        print(json.dumps(jobs, indent=2))
        return 0
    for job in jobs:
        print(
            f"{job['id']}  {job['state']:<9}  {job['progress']:6.1f}%  "
            f"{job['dataset_id']}  {job['created_at']}"
        )
    return 0


def cmd_status(args: argparse.Namespace) -> int:
    with _client(args) as client:
        job = client.job(args.job_id)
        if args.follow and job["state"] not in ("succeeded", "failed", "canceled"):
            job = _follow(client, args.job_id, quiet=False)
    print(json.dumps(job, indent=2))
    return 0 if job["state"] != "failed" else EXIT_JOB_FAILED


def cmd_download(args: argparse.Namespace) -> int:
    with _client(args) as client:
        paths = _download(client, args.job_id, Path(args.out), args.quiet)
    for path in paths:
        print(path)
    return 0


def _guard(func: Any) -> Any:
    """Server trouble as one line and its exit status: unreachable, or the key refused,
    or a server error after the retries: 3; a request refused as invalid: 2."""

    def run(args: argparse.Namespace) -> int:
        try:
            return int(func(args))
        except Unreachable as exc:
            code, message = EXIT_UNREACHABLE, f"server unreachable: {exc}"
        except httpx.TransportError as exc:
            code, message = EXIT_UNREACHABLE, f"server unreachable: {args.server}: {describe(exc)}"
        except ApiError as exc:
            refused = exc.status in (401, 403) or exc.status >= 500
            code = EXIT_UNREACHABLE if refused else EXIT_BAD_INPUT
            message = f"{'server refused' if refused else 'refused'}: {exc}"
        print(f"slam {args.command}: error: {message}", file=sys.stderr)
        return code

    return run


def add_client_commands(subparsers: Any) -> None:
    """Add the client commands to the ``slam`` parser's subparsers."""
    p = subparsers.add_parser(
        "submit",
        help="upload a dataset to a SLAM server and run a job",
        usage="slam submit DATASET --server URL --key KEY [--wait [--out DIR]] [--params FILE] "
        "[options]",
        epilog=EPILOG,
    )
    p.add_argument("dataset", metavar="DATASET", help="dataset folder, zip or tar.gz")
    _connection_options(p)
    p.add_argument("--name", metavar="NAME", default=None, help="label of the dataset")
    p.add_argument(
        "--chunk-scans", metavar="N", type=int, default=None, help="scans per worker task"
    )
    p.add_argument(
        "--webhook-url",
        metavar="URL",
        default=None,
        help="the server POSTs the signed job record here when the job ends",
    )
    p.add_argument("--wait", action="store_true", help="follow the job until it ends")
    p.add_argument(
        "--out", metavar="DIR", default=None, help="with --wait: download the artefacts here"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    add_params_file_option(p)
    add_model_arguments(p, RunParams)
    p.set_defaults(func=_guard(cmd_submit))

    p = subparsers.add_parser("jobs", help="list the jobs on a SLAM server")
    _connection_options(p)
    p.add_argument(
        "--state", choices=["queued", "running", "succeeded", "failed", "canceled"], default=None
    )
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_guard(cmd_jobs))

    p = subparsers.add_parser("status", help="state and progress of a job on a SLAM server")
    p.add_argument("job_id")
    _connection_options(p)
    p.add_argument("--follow", action="store_true", help="show a progress bar until it ends")
    p.set_defaults(func=_guard(cmd_status))

    p = subparsers.add_parser("download", help="download the artefacts of a finished job")
    p.add_argument("job_id")
    _connection_options(p)
    p.add_argument("--out", metavar="DIR", required=True)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_guard(cmd_download))
