"""Strict JSON request bodies: refuse what the JSON spec or the models would mishandle.

Buffers a JSON body (at most 1 MiB) and parses it before anything else sees it: ``NaN``,
``Infinity``, numbers that overflow a float, integers over 64 digits, lone surrogates
(which cannot be encoded, so a 422 echoing them would fail) and invalid UTF-8 are
refused with 422 without echoing the input. The body passed on is canonical: integral
numbers are written as integers (JSON Schema calls 5.0 an integer; the models are strict).
"""

from __future__ import annotations

import json
import math

from fastapi.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

MAX_JSON_BODY = 1 << 20


# --- strict JSON bodies --------------------------------------------------------------------
class _BadJson(ValueError):
    pass


def _refuse_constant(name: str) -> float:
    raise _BadJson(f"{name} is not a number JSON allows")


def _finite_float(text: str) -> float | int:
    if len(text) > 64:
        raise _BadJson("a number longer than 64 characters")
    value = float(text)
    if not math.isfinite(value):
        raise _BadJson(f"number {text[:40]} is out of range")
    return int(value) if value.is_integer() else value


def _bounded_int(text: str) -> int:
    if len(text) > 64:
        raise _BadJson("an integer longer than 64 digits")
    return int(text)


def _check_strings(value: object) -> None:
    """Refuse lone surrogates anywhere (they cannot be encoded as UTF-8, so not echoed)."""
    stack = [value]
    while stack:
        item = stack.pop()
        if isinstance(item, str):
            try:
                item.encode("utf-8")
            except UnicodeEncodeError:
                raise _BadJson("a string holds a lone surrogate (\\ud800-\\udfff)") from None
        elif isinstance(item, dict):
            stack.extend(item.keys())
            stack.extend(item.values())
        elif isinstance(item, list):
            stack.extend(item)


def strict_json(body: bytes) -> tuple[bytes | None, str | None]:
    """``(canonical body, None)`` for strict JSON, else ``(None, why not)``.

    The canonical body writes integral numbers as integers (``5.0`` -> ``5``): JSON has one
    number type and JSON Schema calls 5.0 an integer, while the models are strict.
    """
    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError as exc:
        return None, f"body is not UTF-8 (byte {exc.start})"
    try:
        value = json.loads(
            text,
            parse_constant=_refuse_constant,
            parse_float=_finite_float,
            parse_int=_bounded_int,
        )
        _check_strings(value)
        return json.dumps(value, allow_nan=False).encode(), None
    except _BadJson as exc:
        return None, f"invalid JSON body: {exc}"
    except json.JSONDecodeError as exc:
        return None, f"invalid JSON body: {exc.msg} at line {exc.lineno} column {exc.colno}"
    except RecursionError:
        return None, "invalid JSON body: nested too deeply"


class StrictJsonMiddleware:
    """Buffer JSON request bodies (at most 1 MiB) and refuse what is not strict JSON."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not _is_json(scope):
            await self.app(scope, receive, send)
            return
        chunks: list[bytes] = []
        size = 0
        more = True
        while more:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > MAX_JSON_BODY:
                await _answer(scope, receive, send, 413, f"JSON body over {MAX_JSON_BODY} bytes")
                return
            chunks.append(chunk)
            more = message.get("more_body", False)
        body = b"".join(chunks)
        if body.strip():
            canonical, problem = strict_json(body)
            if canonical is None:
                await _answer(scope, receive, send, 422, str(problem))
                return
            body = canonical
            headers = [(k, v) for k, v in scope["headers"] if k != b"content-length"]
            scope = {**scope, "headers": [*headers, (b"content-length", b"%d" % len(body))]}
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if replayed:
                return await receive()
            replayed = True
            return {"type": "http.request", "body": body, "more_body": False}

        await self.app(scope, replay, send)


def _is_json(scope: Scope) -> bool:
    for key, value in scope.get("headers", []):
        if key == b"content-type":
            return b"json" in value.lower()
    return False


async def _answer(scope: Scope, receive: Receive, send: Send, code: int, detail: str) -> None:
    await JSONResponse({"detail": detail}, status_code=code)(scope, receive, send)
