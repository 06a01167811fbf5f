"""How every failure becomes an HTTP answer: one body shape ``{"detail": str}``, no traceback.

- core errors (``slam_core.errors``): 422 with the core's message (file, line, field);
- request validation: 422 naming each field and reason, never echoing the input;
- JSON bodies are parsed strictly first (``service.strict_json``): non-finite numbers,
  lone surrogates, over-long numbers and invalid UTF-8 are refused before anything could
  echo them;
- Redis unreachable: 503 with ``Retry-After``;
- the storage out of room (``ENOSPC``, ``EDQUOT``): 507, saying so (what was stored
  before is untouched);
- anything else: 500 with a request id, logged once with its traceback
  (:class:`CatchAllMiddleware`), and the connection stays usable.
"""

from __future__ import annotations

import json
import logging
import re
from http import HTTPStatus
from typing import Any

import redis
from fastapi import FastAPI, Request, status
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import Message, Receive, Scope, Send

from service.asgi import HttpMiddleware, request_id_of
from service.settings import Settings
from service.storage import StorageError, is_storage_full
from service.strict_json import StrictJsonMiddleware
from slam_core.errors import ArchiveError, DatasetError, ParameterError, SlamError

log = logging.getLogger("service.errors")

REDIS_RETRY_AFTER_S = 5
STORAGE_FULL_DETAIL = (
    "the server's storage is full: this request was not completed (datasets and results "
    "stored before are untouched); retry once space has been freed (a refused commit "
    "discards its upload: upload again)"
)


def _core_detail(exc: SlamError) -> str:
    if isinstance(exc, ArchiveError):
        return f"invalid archive: {exc}"
    if isinstance(exc, DatasetError):
        return f"invalid dataset: {exc}"
    if isinstance(exc, ParameterError):
        return f"invalid parameters: {exc}"
    return f"invalid request: {exc}"


def _field_errors(exc: RequestValidationError) -> list[dict[str, Any]]:
    out = []
    for error in exc.errors():
        loc = [str(p) for p in error.get("loc", ())]
        if loc and loc[0] in ("body", "query", "path", "header"):
            loc = loc[1:] or loc
        out.append({"loc": ".".join(loc), "msg": str(error.get("msg", "")), "type": error["type"]})
    return out


def validation_detail(exc: RequestValidationError) -> dict[str, Any]:
    errors = _field_errors(exc)
    text = "; ".join(f"{e['loc']}: {e['msg']}" if e["loc"] else e["msg"] for e in errors)
    return {"detail": text or "invalid request", "errors": errors}


def install_error_handlers(app: FastAPI, settings: Settings) -> None:
    """Register the handlers and the two middlewares, and make the OpenAPI document say
    what they answer (call once, in ``create_app``)."""
    _describe_errors(app, settings)

    @app.exception_handler(SlamError)
    async def _core_error(request: Request, exc: SlamError) -> JSONResponse:
        return JSONResponse(
            {"detail": _core_detail(exc)}, status_code=status.HTTP_422_UNPROCESSABLE_CONTENT
        )

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse(
            validation_detail(exc), status_code=status.HTTP_422_UNPROCESSABLE_CONTENT
        )

    @app.exception_handler(StorageError)
    async def _storage_error(request: Request, exc: StorageError) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=status.HTTP_400_BAD_REQUEST)

    async def _redis_down(request: Request, exc: Exception) -> JSONResponse:
        return JSONResponse(
            {"detail": "job database unreachable, retry shortly"},
            status_code=status.HTTP_503_SERVICE_UNAVAILABLE,
            headers={"Retry-After": str(REDIS_RETRY_AFTER_S)},
        )

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> Response:
        if exc.status_code == status.HTTP_405_METHOD_NOT_ALLOWED:
            # Starlette names the methods of the first route matching the path only.
            allowed = _methods_at(request)
            headers = {**(exc.headers or {}), "Allow": ", ".join(sorted(allowed))}
            return JSONResponse(
                {
                    "detail": f"method {request.method} not allowed here; "
                    f"allowed: {', '.join(sorted(allowed))}"
                },
                status_code=405,
                headers=headers,
            )
        return await http_exception_handler(request, exc)

    @app.exception_handler(OSError)
    async def _storage_full(request: Request, exc: OSError) -> JSONResponse:
        if not is_storage_full(exc):
            raise exc  # to the catch-all: a 500 with a request id
        log.error("storage full: %s %s: %s", request.method, request.url.path, exc)
        return JSONResponse(
            {"detail": STORAGE_FULL_DETAIL}, status_code=status.HTTP_507_INSUFFICIENT_STORAGE
        )

    app.add_exception_handler(redis.ConnectionError, _redis_down)
    app.add_exception_handler(redis.TimeoutError, _redis_down)
    app.add_middleware(StrictJsonMiddleware)
    app.add_middleware(CatchAllMiddleware)


def _methods_at(request: Request) -> set[str]:
    """Methods the OpenAPI document lists for the request's path (what ``Allow`` says).

    Of the path templates that match, the most specific (fewest parameters) wins, as in
    routing: ``/v1/datasets/uploads`` is not ``/v1/datasets/{dataset_id}``.
    """
    best: tuple[int, set[str]] | None = None
    for template, operations in request.app.openapi().get("paths", {}).items():
        pattern = re.sub(r"\\\{[^}]*\\\}", "[^/]+", re.escape(template))
        if not re.fullmatch(pattern, request.url.path):
            continue
        params = template.count("{")
        methods = {m.upper() for m in operations if m.upper() in _HTTP_METHODS}
        if best is None or params < best[0]:
            best = (params, methods)
        elif params == best[0]:
            best[1].update(methods)
    return best[1] if best is not None else set()


_HTTP_METHODS = {"GET", "PUT", "POST", "DELETE", "PATCH", "HEAD", "OPTIONS", "TRACE"}


def _describe_errors(app: FastAPI, settings: Settings) -> None:
    """The OpenAPI document as served: every 422 is a ``Message`` (not FastAPI's list), and
    limits that come from the settings are written into the request schemas."""
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        doc = build()
        text = json.dumps(doc).replace(
            '"#/components/schemas/HTTPValidationError"', '"#/components/schemas/Message"'
        )
        doc = json.loads(text)
        schemas = doc.get("components", {}).get("schemas", {})
        schemas.pop("HTTPValidationError", None)
        schemas.pop("ValidationError", None)
        limits = (
            ("UploadCreate", "size", settings.max_upload_bytes),
            ("JobCreate", "chunk_scans", settings.max_chunk_scans),
        )
        for model, field_name, maximum in limits:
            prop = schemas.get(model, {}).get("properties", {}).get(field_name)
            if prop is not None:
                for variant in prop.get("anyOf", [prop]):
                    if variant.get("type") == "integer":
                        variant["maximum"] = maximum
        app.openapi_schema = doc
        return doc

    app.openapi = openapi  # type: ignore[method-assign]


# --- the last resort -----------------------------------------------------------------------
class CatchAllMiddleware(HttpMiddleware):
    """Any exception no handler took becomes a 500 naming a request id; logged once.

    Also gives every error answer the one body shape: a plain-text error from a framework
    part (e.g. a malformed Range header refused by ``FileResponse``) is rewritten as
    ``{"detail": text}``.
    """

    async def http(self, scope: Scope, receive: Receive, send: Send) -> None:
        started = False
        held: Message | None = None  # the start of a plain-text error, until its body
        text = b""

        async def shaping_send(message: Message) -> None:
            nonlocal started, held, text
            if message["type"] == "http.response.start":
                started = True
                if message["status"] >= 400 and not _is_json_response(message):
                    held = message
                    return
            elif held is not None and message["type"] == "http.response.body":
                text += message.get("body", b"")
                if message.get("more_body", False):
                    return
                detail = text.decode("utf-8", "replace").strip() or _reason(held["status"])
                body = json.dumps({"detail": detail}).encode()
                headers = [
                    (k, v)
                    for k, v in held.get("headers", [])
                    if k.lower() not in (b"content-type", b"content-length")
                ]
                headers += [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                ]
                await send({**held, "headers": headers})
                await send({"type": "http.response.body", "body": body})
                held = None
                return
            await send(message)

        try:
            await self.app(scope, receive, shaping_send)
        except Exception:
            request_id = request_id_of(scope)
            log.exception(
                "request %s %s failed (request id %s)", scope["method"], scope["path"], request_id
            )
            if started:
                raise  # nothing sensible can be sent any more; the server closes it
            response = JSONResponse(
                {"detail": f"internal error (request id {request_id})"},
                status_code=500,
                headers={"X-Request-ID": request_id},
            )
            await response(scope, receive, send)


def _is_json_response(message: Message) -> bool:
    for key, value in message.get("headers", []):
        if key.lower() == b"content-type":
            return b"json" in value.lower()
    return False


def _reason(code: int) -> str:
    try:
        return HTTPStatus(code).phrase
    except ValueError:
        return f"HTTP {code}"
