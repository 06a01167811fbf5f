"""/docs and /redoc in a real headless Chromium, with every request off this machine
blocked: the pages must render from the files the service ships (no CDN)."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from typing import Any
from urllib.parse import urlsplit

import httpx
import pytest

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"


@pytest.fixture(scope="module")
def page() -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        yield browser.new_page()
        browser.close()


def _offline(page: Any, api_url: str) -> list[str]:
    """Abort every request to another host; returns the list of those tried."""
    local = urlsplit(api_url).netloc
    blocked: list[str] = []

    def route(r: Any) -> None:
        if urlsplit(r.request.url).netloc == local:
            r.continue_()
        else:
            blocked.append(r.request.url)
            r.abort()

    page.route("**/*", route)
    return blocked


def test_swagger_ui_renders_offline_with_every_operation(page: Any, api_url: str) -> None:
    spec = httpx.get(f"{api_url}/openapi.json").json()
    operations = {(method.upper(), path) for path, ops in spec["paths"].items() for method in ops}
    blocked = _offline(page, api_url)
    page.goto(f"{api_url}/docs")
    page.wait_for_selector(".opblock", timeout=30_000)
    shown = set()
    for block in page.query_selector_all(".opblock-summary"):
        method = block.query_selector(".opblock-summary-method").inner_text().strip()
        path = block.query_selector(".opblock-summary-path").get_attribute("data-path")
        shown.add((method, path))
    assert shown == operations
    assert "SLAM batch service" in page.inner_text(".info .title")
    assert blocked == []


def test_redoc_renders_offline(page: Any, api_url: str) -> None:
    blocked = _offline(page, api_url)
    page.goto(f"{api_url}/redoc")
    spec = httpx.get(f"{api_url}/openapi.json").json()
    summaries = {op["summary"] for ops in spec["paths"].values() for op in ops.values()}
    page.wait_for_selector("text=Start a SLAM job on a dataset", state="attached", timeout=30_000)
    text = page.inner_text("body")
    assert [s for s in summaries if s not in text] == []
    # ReDoc's own "powered by" logo is the one thing it fetches; the page renders without.
    assert [u for u in blocked if not u.startswith("https://cdn.redoc.ly/redoc/logo")] == []
