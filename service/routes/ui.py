"""The web page at ``/ui``: static files shipped in the package, under a strict CSP.

The page is a single-page app (``service/ui/index.html`` and its ES modules) that talks
only to the public ``/v1`` API with the user's key. Every response under ``/ui`` carries a
Content-Security-Policy that allows the page's own origin only (plus ``blob:`` for the
images, video and downloads the page fetched from that origin with its key): no inline
script or style, no other host, no framing.
"""

from __future__ import annotations

import os
from pathlib import Path

from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse, RedirectResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.staticfiles import StaticFiles

UI_DIR = Path(__file__).resolve().parents[1] / "ui"

CONTENT_SECURITY_POLICY = "; ".join(
    [
        "default-src 'self'",
        "script-src 'self'",
        "style-src 'self'",
        "img-src 'self' blob:",
        "media-src 'self' blob:",
        "connect-src 'self'",
        "font-src 'self'",
        "object-src 'none'",
        "base-uri 'none'",
        "form-action 'self'",
        "frame-ancestors 'none'",
    ]
)
SECURITY_HEADERS = {
    "Content-Security-Policy": CONTENT_SECURITY_POLICY,
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "X-Frame-Options": "DENY",
    # Revalidate every time (ETag / 304), so a new version of the page is picked up.
    "Cache-Control": "no-cache",
}

router = APIRouter(prefix="/ui", include_in_schema=False)
_files = StaticFiles(directory=UI_DIR)


def _secured(response: Response) -> Response:
    response.headers.update(SECURITY_HEADERS)
    return response


@router.get("")
def ui_root() -> Response:
    # Relative links in the page resolve against /ui/, not /.
    return _secured(RedirectResponse("/ui/", status_code=308))


@router.api_route("/{path:path}", methods=["GET", "HEAD"])
async def ui_file(path: str, request: Request) -> Response:
    name = os.path.normpath(path) if path else "index.html"
    try:
        response = await _files.get_response(name, request.scope)
    except StarletteHTTPException as exc:
        # The API's one error shape, with the page's headers.
        detail = f"no file {path!r} in the web page"
        response = JSONResponse({"detail": detail}, status_code=exc.status_code)
    return _secured(response)
