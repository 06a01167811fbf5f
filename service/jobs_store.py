"""Job records in Redis, the service's only database, and the per-job lock.

A job is one Redis hash ``slam:job:<id>`` whose values are JSON, so the API (cancel) and
a worker (progress) can each write their own fields without overwriting the other's.
Jobs of a key are indexed in a sorted set by creation time. The lock ``slam:job:<id>:lock``
holds a random token with a TTL that the running chunk's heartbeat keeps extending; it is
released and extended only by its holder (compare-and-set in Lua).
"""

from __future__ import annotations

import json
import secrets
import time
from collections.abc import Iterable
from datetime import UTC, datetime
from enum import StrEnum
from typing import Any, cast

import redis
from redis.backoff import ExponentialBackoff
from redis.retry import Retry

from service.records import RecordStore, encode, new_id
from service.stage_table import BY_NAME, DEFAULT_STAGES


class JobState(StrEnum):
    queued = "queued"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"
    canceled = "canceled"


ACTIVE_SET = "slam:jobs:active"
ACTIVE_STATES = frozenset({JobState.queued, JobState.running})
TERMINAL_STATES = frozenset({JobState.succeeded, JobState.failed, JobState.canceled})


def now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def redis_client(
    url: str,
    retries: int = 40,
    *,
    socket_timeout: float = 10.0,
    connect_timeout: float = 5.0,
    backoff_cap: float = 2.0,
) -> redis.Redis:
    """A client that rides out a Redis restart: it retries on connection errors.

    40 retries with backoff capped at 2 s wait about a minute (workers); the API uses
    :func:`api_redis_client`, so a request fails with 503 in seconds rather than hanging.
    """
    return redis.Redis.from_url(
        url,
        decode_responses=True,
        socket_timeout=socket_timeout,
        socket_connect_timeout=connect_timeout,
        health_check_interval=10,
        retry=Retry(ExponentialBackoff(cap=backoff_cap, base=0.05), retries=retries),
        retry_on_error=[redis.ConnectionError, redis.TimeoutError],
    )


def api_redis_client(url: str) -> redis.Redis:
    """The API's client: a request fails within about 2 s (then 503) while Redis is down.

    Connection refused comes back at once; an unreachable host costs the connect timeout.
    Two retries ride out a dropped connection (a restarted Redis) without a visible error.
    """
    return redis_client(url, 2, socket_timeout=1.5, connect_timeout=0.5, backoff_cap=0.2)


_EXTEND = """
if redis.call('get', KEYS[1]) == ARGV[1] then
  return redis.call('pexpire', KEYS[1], ARGV[2])
end
return 0
"""
_UPDATE_IF_EXISTS = """
if redis.call('exists', KEYS[1]) == 1 then
  redis.call('hset', KEYS[1], unpack(ARGV))
  return 1
end
return 0
"""
_RAISE = """
local current = redis.call('hget', KEYS[1], ARGV[1])
if current and tonumber(current) < tonumber(ARGV[2]) then
  redis.call('hset', KEYS[1], ARGV[1], ARGV[2])
  return 1
end
return 0
"""
_MARK_PART = """
if redis.call('sadd', KEYS[1], ARGV[1]) == 1 then
  redis.call('rpush', KEYS[2], ARGV[2])
  return 1
end
return 0
"""
_RELEASE = """
if redis.call('get', KEYS[1]) == ARGV[1] then
  return redis.call('del', KEYS[1])
end
return 0
"""
# The job lock plus its claim: the claim has no TTL, so a claim without its lock means the
# holder died (or stalled past the TTL) inside a step.
_ACQUIRE_JOB = """
if redis.call('set', KEYS[1], ARGV[1], 'NX', 'PX', ARGV[2]) then
  redis.call('set', KEYS[2], ARGV[1])
  return 1
end
return 0
"""
_RELEASE_JOB = """
local n = 0
if redis.call('get', KEYS[1]) == ARGV[1] then
  n = redis.call('del', KEYS[1])
end
if redis.call('get', KEYS[2]) == ARGV[1] then
  redis.call('del', KEYS[2])
end
return n
"""
_TAKE_ORPHAN = """
if redis.call('exists', KEYS[1]) == 0 and redis.call('exists', KEYS[2]) == 1 then
  redis.call('del', KEYS[2])
  return 1
end
return 0
"""


class JobStore(RecordStore):
    """Create, read, update and index job records."""

    prefix = "slam:job"
    kind = "job"

    @staticmethod
    def dataset_index(dataset_id: str) -> str:
        return f"slam:dataset:{dataset_id}:jobs"

    def create(
        self,
        *,
        owner: str,
        dataset_id: str,
        params: dict[str, Any],
        chunk_scans: int,
        stages: Iterable[str] = DEFAULT_STAGES,
        **extra: Any,
    ) -> dict[str, Any]:
        """A new queued job; ``extra`` fields (e.g. ``stage_weights``, ``webhook``) are
        stored with it."""
        job_id = new_id("job")
        stamp = now_iso()
        record: dict[str, Any] = {
            "id": job_id,
            "owner": owner,
            "dataset_id": dataset_id,
            "params": params,
            "chunk_scans": chunk_scans,
            "stages": list(stages),
            "state": JobState.queued.value,
            "stage": None,
            "cancel_requested": False,
            "progress": 0.0,
            "scans_done": 0,
            "scans_total": None,
            "chunks_done": 0,
            "chunks_total": None,
            "steps_done": 0,
            "stage_step0": 0,
            "enqueued_step": 0,
            "parts_total": 0,
            "parts_done": 0,
            "compute_s": 0.0,
            "timings_s": {},
            "eta_s": None,
            "created_at": stamp,
            "started_at": None,
            "updated_at": stamp,
            "finished_at": None,
            "error": None,
            "artifacts": [],
            **extra,
        }
        pipe = self.r.pipeline()
        pipe.hset(self.key(job_id), mapping=encode(record))
        pipe.zadd(self.owner_index(owner), {job_id: time.time()})
        pipe.sadd(self.dataset_index(dataset_id), job_id)
        pipe.sadd(ACTIVE_SET, job_id)
        pipe.execute()
        return record

    def update(self, job_id: str, **fields: Any) -> None:
        """Set ``fields`` (and ``updated_at``) on an existing job; a deleted job stays gone."""
        fields.setdefault("updated_at", now_iso())
        key = self.key(job_id)
        # HSET on a missing key would resurrect a deleted job with a few fields only.
        args: list[str] = []
        for k, v in encode(fields).items():
            args += [k, v]
        self.r.eval(_UPDATE_IF_EXISTS, 1, key, *args)
        if fields.get("state") in TERMINAL_STATES:
            self.r.srem(ACTIVE_SET, job_id)

    def active_ids(self) -> list[str]:
        """Jobs not yet finished (what the stall sweeper looks at)."""
        return sorted(cast(set[str], self.r.smembers(ACTIVE_SET)))

    def forget_active(self, job_id: str) -> None:
        self.r.srem(ACTIVE_SET, job_id)

    def raise_counter(self, job_id: str, name: str, value: float) -> None:
        """Set a numeric field to ``value`` unless it is already larger."""
        self.r.eval(_RAISE, 1, self.key(job_id), name, value)

    def for_owner(self, owner: str, state: str | None = None) -> list[dict[str, Any]]:
        """The key's jobs, newest first, optionally only those in ``state``."""
        jobs = super().for_owner(owner)
        return [j for j in jobs if state is None or j["state"] == state]

    def jobs_of_dataset(self, dataset_id: str) -> list[dict[str, Any]]:
        ids = cast(set[str], self.r.smembers(self.dataset_index(dataset_id)))
        return self.get_many(sorted(ids))

    def delete(self, job: dict[str, Any]) -> None:
        pipe = self.r.pipeline()
        pipe.delete(
            self.key(job["id"]),
            self.chunk_log_key(job["id"]),
            self.claim_key(job["id"]),
            self.parts_key(job["id"]),
        )
        pipe.zrem(self.owner_index(job["owner"]), job["id"])
        pipe.srem(self.dataset_index(job["dataset_id"]), job["id"])
        pipe.srem(ACTIVE_SET, job["id"])
        pipe.execute()

    # --- the chunk log: one entry per chunk actually committed, for audit and tests ------
    @staticmethod
    def chunk_log_key(job_id: str) -> str:
        return f"slam:job:{job_id}:chunks"

    def log_chunk(self, job_id: str, entry: dict[str, Any]) -> None:
        self.r.rpush(self.chunk_log_key(job_id), json.dumps(entry))

    def chunk_log(self, job_id: str, start: int = 0, stop: int = -1) -> list[dict[str, Any]]:
        """Entries ``start`` to ``stop`` (inclusive; -1: the last) of the chunk log."""
        raw = cast(list[str], self.r.lrange(self.chunk_log_key(job_id), start, stop))
        return [json.loads(x) for x in raw]

    def chunk_log_length(self, job_id: str) -> int:
        return int(self.r.llen(self.chunk_log_key(job_id)))

    # --- the done markers of a fanned-out stage's parts ----------------------------------
    @staticmethod
    def parts_key(job_id: str) -> str:
        return f"slam:job:{job_id}:parts"

    def mark_part_done(self, job_id: str, part: int, log_entry: dict[str, Any]) -> bool:
        """Record part ``part`` as done and append ``log_entry`` to the chunk log, both or
        neither (one script); False when it already was done (a duplicate)."""
        keys = (self.parts_key(job_id), self.chunk_log_key(job_id))
        return bool(self.r.eval(_MARK_PART, 2, *keys, part, json.dumps(log_entry)))

    def parts_done(self, job_id: str) -> set[int]:
        return {int(p) for p in cast(set[str], self.r.smembers(self.parts_key(job_id)))}

    def clear_parts(self, job_id: str) -> None:
        self.r.delete(self.parts_key(job_id))

    # --- the per-job lock --------------------------------------------------------------
    @staticmethod
    def lock_key(job_id: str) -> str:
        return f"slam:job:{job_id}:lock"

    @staticmethod
    def claim_key(job_id: str) -> str:
        return f"slam:job:{job_id}:claim"

    def acquire_lock(self, job_id: str, ttl_s: float) -> str | None:
        token = secrets.token_hex(16)
        keys = (self.lock_key(job_id), self.claim_key(job_id))
        ok = self.r.eval(_ACQUIRE_JOB, 2, *keys, token, int(ttl_s * 1000))
        return token if ok else None

    def extend_lock(self, job_id: str, token: str, ttl_s: float) -> bool:
        return bool(self.r.eval(_EXTEND, 1, self.lock_key(job_id), token, int(ttl_s * 1000)))

    def release_lock(self, job_id: str, token: str) -> None:
        self.r.eval(_RELEASE_JOB, 2, self.lock_key(job_id), self.claim_key(job_id), token)

    def take_orphan(self, job_id: str) -> bool:
        """True (once) when the lock expired without release: its holder died in a step."""
        keys = (self.lock_key(job_id), self.claim_key(job_id))
        return bool(self.r.eval(_TAKE_ORPHAN, 2, *keys))

    def holds_lock(self, job_id: str, token: str) -> bool:
        return self.r.get(self.lock_key(job_id)) == token

    def is_locked(self, job_id: str) -> bool:
        return bool(self.r.exists(self.lock_key(job_id)))


def overall_progress(stages: list[str], stage: str | None, stage_fraction: float) -> float:
    """Percent done over all stages, each weighted by its row of the stage table."""
    weights = [BY_NAME[s].weight if s in BY_NAME else 0.05 for s in stages]
    total = sum(weights) or 1.0
    if stage is None or stage not in stages:
        return 0.0
    i = stages.index(stage)
    done = sum(weights[:i]) + weights[i] * min(max(stage_fraction, 0.0), 1.0)
    return round(100.0 * done / total, 2)
