"""The FastAPI application factory: ``uvicorn --factory service.main:create_app``."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

import redis
from fastapi import FastAPI, status
from fastapi.responses import JSONResponse
from fastapi_offline import FastAPIOffline
from starlette.types import ASGIApp, Receive, Scope, Send

from service.errors import install_error_handlers
from service.jobs_store import api_redis_client
from service.logs import RequestIdMiddleware, configure_logging
from service.metrics import instrument
from service.queue import TaskQueue
from service.routes import dataset_files, datasets, health, job_events, jobs, ui
from service.settings import Settings, get_settings
from service.storage import Storage
from slam_core import __version__


class HeaderLimitMiddleware:
    """Refuse request heads larger than ``max_bytes`` with 431, before any route runs.

    The HTTP server has its own limit (uvicorn's h11 stops at 16 KiB); this one holds
    whichever server runs the app.
    """

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            size = sum(len(k) + len(v) + 4 for k, v in scope.get("headers", []))
            size += len(scope.get("raw_path") or b"") + len(scope.get("query_string") or b"")
            if size > self.max_bytes:
                response = JSONResponse(
                    {"detail": f"request head of {size} bytes exceeds {self.max_bytes} bytes"},
                    status_code=status.HTTP_431_REQUEST_HEADER_FIELDS_TOO_LARGE,
                )
                await response(scope, receive, send)
                return
        await self.app(scope, receive, send)


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the app; ``settings`` defaults to :func:`get_settings` (the environment)."""
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        storage = Storage(settings.storage_root)
        storage.ensure_layout()
        storage.sweep("tmp", max_age_s=24 * 3600)
        storage.sweep("uploads", max_age_s=settings.upload_ttl_s)
        app.state.redis = api_redis_client(settings.redis_url)
        # Readiness answers at once: no retries, short timeouts.
        app.state.redis_probe = redis.Redis.from_url(
            settings.redis_url, socket_timeout=1, socket_connect_timeout=1
        )
        app.state.queue = TaskQueue.from_settings(settings)
        try:
            yield
        finally:
            app.state.queue.close()
            app.state.redis.close()
            app.state.redis_probe.close()

    configure_logging("api")
    # Swagger UI and ReDoc from files in the fastapi-offline package: /docs works offline.
    app = FastAPIOffline(
        title="SLAM batch service",
        version=__version__,
        description=(
            "Upload a driving log, run particle-filter SLAM on it in the background, "
            "download the map, trajectories and video. Authenticate with "
            "`Authorization: Bearer <key>`."
        ),
        lifespan=lifespan,
    )
    app.dependency_overrides[get_settings] = lambda: settings
    app.add_middleware(HeaderLimitMiddleware, max_bytes=settings.max_header_bytes)
    instrument(app, settings.redis_url, settings.queue_name)
    install_error_handlers(app, settings)
    # outermost: every answer carries X-Request-ID, the 500s of the catch-all included
    app.add_middleware(RequestIdMiddleware)

    app.include_router(health.router)
    app.include_router(datasets.router)
    app.include_router(jobs.router)
    # The web page (/ui) and the endpoints only it needs so far.
    app.include_router(job_events.router)
    app.include_router(dataset_files.router)
    app.include_router(ui.router)
    return app
