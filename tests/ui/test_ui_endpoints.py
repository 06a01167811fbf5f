"""What the web page needs from the API, over real HTTP: the page's files under a strict
CSP, the job's server-sent events, and the dataset's ground truth; each key sees only its
own."""

from __future__ import annotations

import json
import re
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

import httpx
from svc_harness import KEYS, Worker

from service.client import SlamClient

ALICE, BOB = KEYS["alice"], KEYS["bob"]


class _Tags(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.tags: list[tuple[str, dict[str, str | None]]] = []
        self.script_text = ""
        self._in_script = False

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.tags.append((tag, dict(attrs)))
        self._in_script = tag == "script"

    def handle_endtag(self, tag: str) -> None:
        self._in_script = False

    def handle_data(self, data: str) -> None:
        if self._in_script:
            self.script_text += data.strip()


def test_page_is_served_with_a_strict_csp(api_url: str) -> None:
    redirect = httpx.get(f"{api_url}/ui")
    assert redirect.status_code == 308 and redirect.headers["location"] == "/ui/"
    page = httpx.get(f"{api_url}/ui/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    for path in ("/ui/", "/ui/js/app.js", "/ui/vendor/leaflet/leaflet.js", "/ui/nothing-here"):
        csp = httpx.get(f"{api_url}{path}").headers["content-security-policy"]
        directives = dict(d.strip().split(" ", 1) for d in csp.split(";"))
        assert directives["default-src"] == "'self'"
        assert directives["script-src"] == "'self'", "scripts from the page's origin only"
        assert directives["connect-src"] == "'self'"
        assert directives["frame-ancestors"] == "'none'"
        assert "unsafe-inline" not in csp and "unsafe-eval" not in csp and "http" not in csp
    # No inline script or handler anywhere in the page: everything is a file from /ui.
    parser = _Tags()
    parser.feed(page.text)
    scripts = [attrs for tag, attrs in parser.tags if tag == "script"]
    assert scripts and all(a.get("src") for a in scripts)
    assert parser.script_text == ""
    assert not [a for _, attrs in parser.tags for a in attrs if a.startswith("on")]
    assert not re.search(r"https?://", page.text), "the page loads nothing from another host"
    assert (
        httpx.get(f"{api_url}/ui/js/app.js").headers["content-type"].startswith("text/javascript")
    )


def test_page_files_stay_inside_the_page_folder(api_url: str) -> None:
    for path in ("/ui/../service/main.py", "/ui/%2e%2e/main.py", "/ui/..%2fsettings.py"):
        response = httpx.get(f"{api_url}{path}")
        assert response.status_code == 404, path
        assert "create_app" not in response.text
        assert "detail" in response.json()


def _events(response: httpx.Response) -> list[tuple[str, Any]]:
    """Parse a text/event-stream body into (event, data) pairs."""
    events = []
    for block in response.text.split("\n\n"):
        lines = [ln for ln in block.split("\n") if ln and not ln.startswith(":")]
        kind = next((ln[7:] for ln in lines if ln.startswith("event: ")), "message")
        data = "\n".join(ln[6:] for ln in lines if ln.startswith("data: "))
        if data:
            events.append((kind, json.loads(data)))
    return events


def test_job_events_stream_the_record_until_the_end(
    api_url: str, worker: Worker, alice_dataset: dict[str, Any]
) -> None:
    with SlamClient(api_url, ALICE) as alice:
        # long enough (about 2 s, in several steps) for the 0.5 s polls to see it mid-way: with
        # 30 particles in 200-scan chunks it took 0.66 s and a CI run saw only 0 and 100
        job = alice.create_job(alice_dataset["id"], {"particles": 300, "seed": 2}, chunk_scans=50)
    headers = {"Authorization": f"Bearer {ALICE}"}
    with httpx.stream(
        "GET", f"{api_url}/v1/jobs/{job['id']}/events", headers=headers, timeout=240
    ) as stream:
        assert stream.status_code == 200
        assert stream.headers["content-type"].startswith("text/event-stream")
        stream.read()
    events = _events(stream)
    kinds = [k for k, _ in events]
    assert kinds[-1] == "end" and set(kinds[:-1]) == {"job"}
    records = [d for k, d in events if k == "job"]
    assert records[-1]["state"] == "succeeded" and records[-1]["progress"] == 100.0
    progress = [r["progress"] for r in records]
    assert progress == sorted(progress) and any(0 < p < 100 for p in progress), progress
    stamps = [r["updated_at"] for r in records]
    assert len(stamps) == len(set(stamps)), "a record is sent only when it changed"
    assert {r["id"] for r in records} == {job["id"]}

    # Another key, or none, gets nothing of it.
    bob = httpx.get(
        f"{api_url}/v1/jobs/{job['id']}/events", headers={"Authorization": f"Bearer {BOB}"}
    )
    assert bob.status_code == 404 and bob.json()["detail"] == f"no job {job['id']}"
    assert httpx.get(f"{api_url}/v1/jobs/{job['id']}/events").status_code == 401


def test_ground_truth_of_a_dataset(
    api_url: str, alice_dataset: dict[str, Any], drive: Path
) -> None:
    path = f"{api_url}/v1/datasets/{alice_dataset['id']}/ground_truth.tum"
    mine = httpx.get(path, headers={"Authorization": f"Bearer {ALICE}"})
    assert mine.status_code == 200
    assert mine.content == (drive / "ground_truth.tum").read_bytes()
    theirs = httpx.get(path, headers={"Authorization": f"Bearer {BOB}"})
    assert theirs.status_code == 404
    assert theirs.json()["detail"] == f"no dataset {alice_dataset['id']}"


def test_the_schema_the_form_is_built_from_is_public(api_url: str) -> None:
    # The page reads RunParams from /openapi.json without the key (it holds no data).
    spec = httpx.get(f"{api_url}/openapi.json").json()
    params = spec["components"]["schemas"]["JobCreate"]["properties"]["params"]
    assert params["$ref"].endswith("/RunParams")
