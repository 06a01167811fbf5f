"""What the service's ASGI middlewares share: the pass-through of non-HTTP traffic and the
request id (the client's ``X-Request-ID`` when it is safe to log, else a new one)."""

from __future__ import annotations

import re
import uuid

from starlette.types import ASGIApp, Receive, Scope, Send

REQUEST_ID_HEADER = "X-Request-ID"
_GOOD_ID = re.compile(r"^[A-Za-z0-9._:-]{1,128}$")


def request_id_of(scope: Scope) -> str:
    """The id an outer middleware gave the request, else the client's if it is safe to log,
    else a new one."""
    state = scope.get("state") or {}
    if isinstance(state.get("request_id"), str):
        return str(state["request_id"])
    given = dict(scope.get("headers") or []).get(b"x-request-id", b"").decode("latin-1")
    return given if _GOOD_ID.match(given) else uuid.uuid4().hex


class HttpMiddleware:
    """An ASGI middleware of HTTP requests: lifespan and other traffic pass straight through
    to ``app``; subclasses implement :meth:`http`."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        await self.http(scope, receive, send)

    async def http(self, scope: Scope, receive: Receive, send: Send) -> None:
        raise NotImplementedError
