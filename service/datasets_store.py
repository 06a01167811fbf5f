"""Dataset and upload records in Redis (hashes of JSON values, indexed per key)."""

from __future__ import annotations

import json
import secrets
import time
from typing import Any, cast

import redis

from service.jobs_store import _EXTEND, _RELEASE, now_iso
from service.records import RecordStore, encode, new_id


class DatasetStore(RecordStore):
    """Registered datasets, indexed per key by registration time."""

    prefix = "slam:dataset"
    kind = "dataset"

    @staticmethod
    def new_id() -> str:
        return new_id("ds")

    def register(self, record: dict[str, Any]) -> None:
        """Make a fully unpacked and validated dataset visible (the last step of an upload)."""
        pipe = self.r.pipeline()
        pipe.hset(self.key(record["id"]), mapping=encode(record))
        pipe.zadd(self.owner_index(record["owner"]), {record["id"]: time.time()})
        pipe.execute()

    def count(self, owner: str) -> int:
        return int(self.r.zcard(self.owner_index(owner)))

    def stored_bytes(self, owner: str) -> int:
        """Disk bytes of the key's datasets (unpacked size; upload size for old records)."""
        return sum(int(r.get("stored_bytes", r["size_bytes"])) for r in self.for_owner(owner))

    def delete(self, record: dict[str, Any]) -> None:
        pipe = self.r.pipeline()
        pipe.delete(self.key(record["id"]))
        pipe.zrem(self.owner_index(record["owner"]), record["id"])
        pipe.execute()


class UploadStore(RecordStore):
    """Chunked uploads in progress. The bytes received so far are the file's size on disk."""

    prefix = "slam:upload"
    kind = "upload"

    def __init__(self, client: redis.Redis, ttl_s: int) -> None:
        super().__init__(client)
        self.ttl_s = ttl_s

    def create(self, *, owner: str, name: str, size: int, sha256: str | None) -> dict[str, Any]:
        record: dict[str, Any] = {
            "id": new_id("up"),
            "owner": owner,
            "name": name,
            "size": size,
            "sha256": sha256,
            "created_at": now_iso(),
        }
        pipe = self.r.pipeline()
        pipe.hset(self.key(record["id"]), mapping=encode(record))
        pipe.expire(self.key(record["id"]), self.ttl_s)
        pipe.zadd(self.owner_index(owner), {record["id"]: time.time() + self.ttl_s})
        pipe.execute()
        return record

    def open_uploads(self, owner: str) -> list[dict[str, Any]]:
        """The key's unfinished uploads (expired ones are dropped from the index first)."""
        index = self.owner_index(owner)
        self.r.zremrangebyscore(index, "-inf", time.time())
        records = self.get_many(cast(list[str], self.r.zrange(index, 0, -1)))
        return [r for r in records if not r.get("dataset_id")]

    def mark_committed(self, upload_id: str, owner: str, dataset_id: str) -> None:
        """Keep the record a while after commit so a retried commit gets the same dataset."""
        pipe = self.r.pipeline()
        pipe.hset(self.key(upload_id), "dataset_id", json.dumps(dataset_id))
        pipe.expire(self.key(upload_id), 24 * 3600)
        pipe.zrem(self.owner_index(owner), upload_id)
        pipe.execute()

    def touch(self, upload_id: str, owner: str) -> None:
        pipe = self.r.pipeline()
        pipe.expire(self.key(upload_id), self.ttl_s)
        pipe.zadd(self.owner_index(owner), {upload_id: time.time() + self.ttl_s}, xx=True)
        pipe.execute()

    def delete(self, upload_id: str, owner: str) -> None:
        pipe = self.r.pipeline()
        pipe.delete(self.key(upload_id), self.lock_key(upload_id))
        pipe.zrem(self.owner_index(owner), upload_id)
        pipe.execute()

    @staticmethod
    def lock_key(upload_id: str) -> str:
        return f"slam:upload:{upload_id}:lock"

    def try_lock(self, upload_id: str, ttl_s: float) -> str | None:
        """One writer per upload at a time (a retried client may overlap its old request).

        Returns the holder's token. The TTL is short and renewed by the holder
        (:meth:`renew`), so the lock of a killed API process frees itself quickly.
        """
        token = secrets.token_hex(16)
        ok = self.r.set(self.lock_key(upload_id), token, nx=True, px=int(ttl_s * 1000))
        return token if ok else None

    def renew(self, upload_id: str, token: str, ttl_s: float) -> bool:
        return bool(self.r.eval(_EXTEND, 1, self.lock_key(upload_id), token, int(ttl_s * 1000)))

    def unlock(self, upload_id: str, token: str) -> None:
        self.r.eval(_RELEASE, 1, self.lock_key(upload_id), token)
