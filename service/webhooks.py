"""Job notifications: a signed POST of the job record (as ``GET /v1/jobs/{id}``, plus its
``artifacts``) to the client's ``webhook_url`` when the job ends (succeeded, failed or
canceled).

Only hosts in ``SLAM_WEBHOOK_ALLOWED_HOSTS`` are called (checked when the job is created
and again before each call), so a job cannot make the service send requests to arbitrary
internal addresses; redirects are not followed. The body is signed with HMAC-SHA256 under
a secret of the API key (``webhook_secret(key)``, which the client can compute itself):

    X-Slam-Signature: t=<unix seconds>,v1=<hex HMAC-SHA256(secret, "<t>." + body)>

Delivery is a worker task (``slam.webhook``) retried with exponential backoff, at most
``SLAM_WEBHOOK_MAX_ATTEMPTS`` times; the outcome is kept in the job's ``webhook`` field.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import time
from typing import Any
from urllib.parse import urlsplit

import httpx

from service.deps import owner_of
from service.jobs_store import JobStore
from service.metrics import record_finished
from service.models import JobPublic
from service.queue import TaskQueue
from service.settings import Settings
from slam_core import __version__

SIGNATURE_HEADER = "X-Slam-Signature"
EVENT_HEADER = "X-Slam-Event"


def webhook_secret(api_key: str) -> str:
    """The signing secret of an API key (hex); the client derives the same one."""
    return hmac.new(api_key.encode(), b"slam-service webhook v1", hashlib.sha256).hexdigest()


def sign(secret: str, body: bytes, timestamp: int) -> str:
    digest = hmac.new(secret.encode(), f"{timestamp}.".encode() + body, hashlib.sha256)
    return f"t={timestamp},v1={digest.hexdigest()}"


def verify(secret: str, body: bytes, header: str, max_age_s: float = 300.0) -> bool:
    """True if ``header`` signs ``body`` with ``secret`` and is at most ``max_age_s`` old."""
    parts = dict(p.split("=", 1) for p in header.split(",") if "=" in p)
    try:
        stamp = int(parts["t"])
    except (KeyError, ValueError):
        return False
    expected = sign(secret, body, stamp)
    return hmac.compare_digest(expected, header) and abs(time.time() - stamp) <= max_age_s


def refusal(url: str, settings: Settings) -> str | None:
    """Why ``url`` may not be called (None: it may)."""
    try:
        parts = urlsplit(url)
        host = (parts.hostname or "").lower()
        _ = parts.port  # raises on a port out of range
    except ValueError as exc:  # e.g. an unclosed IPv6 bracket, port 99999
        return f"webhook_url: not a URL: {exc}"
    if parts.scheme not in ("http", "https"):
        return f"webhook_url: must be http or https, got {parts.scheme or 'none'!r}"
    allowed = [h.lower() for h in settings.webhook_allowed_hosts]
    if host not in allowed:
        listed = ", ".join(allowed) if allowed else "none: webhooks are off"
        return (
            f"webhook_url: host {host!r} is not in SLAM_WEBHOOK_ALLOWED_HOSTS (allowed: {listed})"
        )
    return None


def backoff_s(attempt: int, settings: Settings) -> float:
    """Seconds before retry ``attempt`` (1, 2, ...): doubling from the base, capped."""
    return min(settings.webhook_backoff_s * 2 ** (attempt - 1), 300.0)


def deliver(url: str, record: dict[str, Any], secret: str, timeout_s: float) -> int:
    """POST the record once; returns the HTTP status (raises httpx errors)."""
    body = json.dumps(record, separators=(",", ":"), sort_keys=True).encode()
    headers = {
        "Content-Type": "application/json",
        "User-Agent": f"slam-service/{__version__}",
        EVENT_HEADER: f"job.{record['state']}",
        SIGNATURE_HEADER: sign(secret, body, int(time.time())),
    }
    with httpx.Client(timeout=timeout_s, follow_redirects=False) as client:
        return client.post(url, content=body, headers=headers).status_code


def job_finished(jobs: JobStore, queue: TaskQueue, job_id: str, state: str) -> None:
    """A job reached ``state`` (terminal): count it, and send its webhook task if it has one."""
    record_finished(jobs.r, state)
    job = jobs.get(job_id)
    if job is not None and job.get("webhook"):
        queue.send_webhook(job_id)


def send_webhook(
    jobs: JobStore, queue: TaskQueue, settings: Settings, job_id: str, attempt: int
) -> str:
    """Attempt ``attempt`` at calling a job's webhook; schedules the next one on failure.
    Returns what happened (for the worker's log)."""
    job = jobs.get(job_id)
    if job is None or not job.get("webhook"):
        return "no-webhook"
    hook = dict(job["webhook"])
    url = str(hook["url"])
    key = next((k for k in settings.api_keys if owner_of(k) == job["owner"]), None)
    problem = refusal(url, settings) or (None if key else "the job's API key is not configured")
    status, error = None, problem
    if problem is None and key is not None:
        try:
            record = JobPublic.model_validate(job).model_dump(mode="json")
            record["artifacts"] = job.get("artifacts") or []  # names, sizes, SHA-256
            status = deliver(url, record, webhook_secret(key), settings.webhook_timeout_s)
            error = None if 200 <= status < 300 else f"HTTP {status}"
        except (httpx.HTTPError, httpx.InvalidURL) as exc:
            error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    retry = error is not None and problem is None and attempt < settings.webhook_max_attempts
    hook.update(attempts=attempt, last_status=status, last_error=error)
    hook["state"] = "delivered" if error is None else ("pending" if retry else "failed")
    jobs.update(job_id, webhook=hook, updated_at=job["updated_at"])
    if retry:
        queue.send_webhook(job_id, attempt + 1, countdown=backoff_s(attempt, settings))
    return str(hook["state"])
