"""Records in Redis: one hash per record, ``<prefix>:<id>``, whose values are JSON.

JSON per field (not one JSON blob) lets two writers (the API cancelling, a worker
reporting progress) each set their own fields without overwriting the other's.
"""

from __future__ import annotations

import json
import secrets
from collections.abc import Iterable
from typing import Any, ClassVar, cast

import redis


def new_id(prefix: str) -> str:
    return f"{prefix}_{secrets.token_hex(8)}"


def encode(fields: dict[str, Any]) -> dict[Any, Any]:
    return {k: json.dumps(v) for k, v in fields.items()}


def decode(raw: dict[str, str]) -> dict[str, Any]:
    return {k: json.loads(v) for k, v in raw.items()}


class RecordStore:
    """Reads the records of one kind; a subclass names the kind's key ``prefix``.

    The records of an API key are indexed in the sorted set ``<prefix>s:owner:<key>``
    (scored by creation time, uploads by expiry time).
    """

    prefix: ClassVar[str]
    kind: ClassVar[str]  # what a user calls one, in messages

    def __init__(self, client: redis.Redis) -> None:
        self.r = client

    @classmethod
    def key(cls, record_id: str) -> str:
        return f"{cls.prefix}:{record_id}"

    @classmethod
    def owner_index(cls, owner: str) -> str:
        return f"{cls.prefix}s:owner:{owner}"

    def for_owner(self, owner: str) -> list[dict[str, Any]]:
        """The key's records, highest score (newest) first."""
        return self.get_many(cast(list[str], self.r.zrevrange(self.owner_index(owner), 0, -1)))

    def get(self, record_id: str) -> dict[str, Any] | None:
        raw = cast(dict[str, str], self.r.hgetall(self.key(record_id)))
        return decode(raw) if raw else None

    def get_many(self, ids: Iterable[str]) -> list[dict[str, Any]]:
        """The records of ``ids`` in that order (one round trip), missing ones left out."""
        pipe = self.r.pipeline()
        for record_id in ids:
            pipe.hgetall(self.key(record_id))
        return [decode(raw) for raw in pipe.execute() if raw]
