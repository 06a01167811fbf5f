"""Dataset and upload records in Redis (hashes of JSON values, indexed per key)."""

from __future__ import annotations

import json
import time
from typing import Any, cast

import redis

from service.jobs_store import _decode, _encode, new_id, now_iso


class DatasetStore:
    def __init__(self, client: redis.Redis) -> None:
        self.r = client

    @staticmethod
    def key(dataset_id: str) -> str:
        return f"slam:dataset:{dataset_id}"

    @staticmethod
    def owner_index(owner: str) -> str:
        return f"slam:datasets:owner:{owner}"

    @staticmethod
    def new_id() -> str:
        return new_id("ds")

    def register(self, record: dict[str, Any]) -> None:
        """Make a fully unpacked and validated dataset visible (the last step of an upload)."""
        pipe = self.r.pipeline()
        pipe.hset(self.key(record["id"]), mapping=_encode(record))
        pipe.zadd(self.owner_index(record["owner"]), {record["id"]: time.time()})
        pipe.execute()

    def get(self, dataset_id: str) -> dict[str, Any] | None:
        raw = cast(dict[str, str], self.r.hgetall(self.key(dataset_id)))
        return _decode(raw) if raw else None

    def for_owner(self, owner: str) -> list[dict[str, Any]]:
        ids = cast(list[str], self.r.zrevrange(self.owner_index(owner), 0, -1))
        pipe = self.r.pipeline()
        for dataset_id in ids:
            pipe.hgetall(self.key(dataset_id))
        return [_decode(raw) for raw in pipe.execute() if raw]

    def delete(self, record: dict[str, Any]) -> None:
        pipe = self.r.pipeline()
        pipe.delete(self.key(record["id"]))
        pipe.zrem(self.owner_index(record["owner"]), record["id"])
        pipe.execute()


class UploadStore:
    """Chunked uploads in progress. The bytes received so far are the file's size on disk."""

    def __init__(self, client: redis.Redis, ttl_s: int) -> None:
        self.r = client
        self.ttl_s = ttl_s

    @staticmethod
    def key(upload_id: str) -> str:
        return f"slam:upload:{upload_id}"

    def create(self, *, owner: str, name: str, size: int, sha256: str | None) -> dict[str, Any]:
        record: dict[str, Any] = {
            "id": new_id("up"),
            "owner": owner,
            "name": name,
            "size": size,
            "sha256": sha256,
            "created_at": now_iso(),
        }
        self.r.hset(self.key(record["id"]), mapping=_encode(record))
        self.r.expire(self.key(record["id"]), self.ttl_s)
        return record

    def mark_committed(self, upload_id: str, dataset_id: str) -> None:
        """Keep the record a while after commit so a retried commit gets the same dataset."""
        self.r.hset(self.key(upload_id), "dataset_id", json.dumps(dataset_id))
        self.r.expire(self.key(upload_id), 24 * 3600)

    def get(self, upload_id: str) -> dict[str, Any] | None:
        raw = cast(dict[str, str], self.r.hgetall(self.key(upload_id)))
        return _decode(raw) if raw else None

    def touch(self, upload_id: str) -> None:
        self.r.expire(self.key(upload_id), self.ttl_s)

    def delete(self, upload_id: str) -> None:
        self.r.delete(self.key(upload_id), self.lock_key(upload_id))

    @staticmethod
    def lock_key(upload_id: str) -> str:
        return f"slam:upload:{upload_id}:lock"

    def try_lock(self, upload_id: str, ttl_s: int = 600) -> bool:
        """One writer per upload at a time (a retried client may overlap its old request)."""
        return bool(self.r.set(self.lock_key(upload_id), "1", nx=True, ex=ttl_s))

    def unlock(self, upload_id: str) -> None:
        self.r.delete(self.lock_key(upload_id))
