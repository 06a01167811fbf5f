"""Liveness (the process answers) and readiness (Redis and storage reachable)."""

from __future__ import annotations

import redis
from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse

from service.deps import StorageDep
from service.models import Health
from slam_core import __version__

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health, summary="The API process is up")
def healthz() -> Health:
    return Health(status="ok", version=__version__)


@router.get(
    "/readyz",
    response_model=Health,
    responses={503: {"model": Health}},
    summary="Redis and the storage root are reachable",
)
def readyz(request: Request, storage: StorageDep) -> JSONResponse:
    probe: redis.Redis = request.app.state.redis_probe
    checks: dict[str, str] = {}
    try:
        probe.ping()
        checks["redis"] = "ok"
    except redis.RedisError as exc:
        checks["redis"] = f"unreachable: {exc}"
    checks["storage"] = "ok" if storage.is_reachable() else "not writable"
    ready = all(v == "ok" for v in checks.values())
    body = Health(status="ready" if ready else "not ready", version=__version__, checks=checks)
    return JSONResponse(body.model_dump(), status_code=200 if ready else 503)
