"""Helpers of the browser tests: a watch on what a page logs and requests, logging in,
screenshots, and counting colours in a screenshot of the map viewer."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

SCREENS = Path(__file__).resolve().parents[1] / "_screens"

# Colours the viewer draws (RGB): occupancy.png's scheme and the SLAM path.
OCCUPIED = (255, 255, 255)
FREE = (0, 0, 0)
UNKNOWN = (70, 70, 110)
SLAM_RED = (255, 40, 40)


@dataclass
class PageWatch:
    """Everything a page printed to its console, threw, and requested."""

    console: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    urls: list[str] = field(default_factory=list)

    @classmethod
    def attach(cls, page: Any) -> PageWatch:
        watch = cls()
        page.on("console", lambda m: watch.console.append(f"{m.type}: {m.text}"))
        page.on("pageerror", lambda e: watch.errors.append(str(e)))
        page.on("request", lambda r: watch.urls.append(r.url))
        return watch

    def assert_clean(self, key: str) -> None:
        """No script error, no CSP violation, and the key in no URL and no console line."""
        assert not self.errors, f"errors thrown in the page: {self.errors}"
        violations = [c for c in self.console if "Content Security Policy" in c]
        assert not violations, f"CSP violations: {violations}"
        assert self.urls, "the page made no request at all"
        assert not [u for u in self.urls if key in u], "the key appeared in a URL"
        assert not [c for c in self.console if key in c], "the key appeared in the console"


def shot(page: Any, name: str, full_page: bool = True) -> Path:
    SCREENS.mkdir(parents=True, exist_ok=True)
    path = SCREENS / f"{name}.png"
    page.screenshot(path=str(path), full_page=full_page)
    return path


def login(page: Any, base_url: str, key: str, route: str = "#/jobs") -> None:
    page.goto(f"{base_url}/ui/{route}")
    page.fill("#api-key", key)
    page.click("text=Use this key")


def colour_counts(png: bytes, tolerance: int = 12, margin: int = 2) -> dict[str, int]:
    """Pixels of each viewer colour in a PNG screenshot (within ``tolerance`` per channel),
    leaving out ``margin`` pixels at the edges (an element's box may end mid-pixel and show
    the page's white behind it)."""
    bgr = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert bgr is not None, "the screenshot is not a PNG"
    rgb = bgr[margin:-margin, margin:-margin, ::-1].astype(np.int16)
    colours = {"occupied": OCCUPIED, "free": FREE, "unknown": UNKNOWN, "slam": SLAM_RED}
    return {
        name: int((np.abs(rgb - np.array(c, np.int16)).max(axis=2) <= tolerance).sum())
        for name, c in colours.items()
    }
