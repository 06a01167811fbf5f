"""What the service tells its users besides the results: a signed webhook received by a
real HTTP server, the job log, the effective parameters, the all-in-one zip, HEAD on an
artefact, request ids, JSON logs, Prometheus metrics, one version, working examples."""

from __future__ import annotations

import hashlib
import io
import json
import subprocess
import threading
import time
import zipfile
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import httpx
import pytest
from svc_harness import KEYS, PYTHON, REPO, ApiServer, Worker

from service.client import SlamClient
from service.webhooks import SIGNATURE_HEADER, verify, webhook_secret
from slam_core import __version__
from slam_core.config import RunParams

PARAMS = {"particles": 20, "seed": 1, "max_scans": 600, "frame_every": 300}


class Receiver:
    """An HTTP server on 127.0.0.1 that records each POST; the first ``fail_first``
    answers are 500, the rest 204."""

    def __init__(self, fail_first: int) -> None:
        self.calls: list[dict[str, Any]] = []
        receiver = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:  # noqa: N802 (http.server's name)
                body = self.rfile.read(int(self.headers["Content-Length"]))
                receiver.calls.append({"headers": dict(self.headers), "body": body})
                self.send_response(500 if len(receiver.calls) <= fail_first else 204)
                self.send_header("Content-Length", "0")
                self.end_headers()

            def log_message(self, *args: object) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_port}/hook"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    def __enter__(self) -> Receiver:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture(scope="module")
def finished_job(
    api_url: str, drive_dataset: dict[str, Any], shared_worker: Worker
) -> Iterator[tuple[dict[str, Any], Receiver]]:
    with Receiver(fail_first=1) as receiver, SlamClient(api_url, KEYS["alice"]) as alice:
        job = alice.create_job(str(drive_dataset["id"]), PARAMS, webhook_url=receiver.url)
        job = alice.wait(job["id"], poll_s=0.5, timeout_s=300)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and (job.get("webhook") or {}).get("state") == "pending":
            time.sleep(0.3)
            job = alice.job(job["id"])
        yield job, receiver


def test_webhook_is_signed_retried_and_recorded(
    finished_job: tuple[dict[str, Any], Receiver],
) -> None:
    job, receiver = finished_job
    assert job["state"] == "succeeded", job
    assert job["webhook"]["state"] == "delivered", job["webhook"]
    assert job["webhook"]["attempts"] == 2 and job["webhook"]["last_status"] == 204
    assert len(receiver.calls) == 2  # a 500, then delivered after the backoff
    secret = webhook_secret(KEYS["alice"])
    for call in receiver.calls:
        headers = {k.lower(): v for k, v in call["headers"].items()}
        assert verify(secret, call["body"], headers[SIGNATURE_HEADER.lower()])
        assert not verify(webhook_secret(KEYS["bob"]), call["body"], headers["x-slam-signature"])
        assert headers["x-slam-event"] == "job.succeeded"
        record = json.loads(call["body"])
        assert record["id"] == job["id"] and record["state"] == "succeeded"
        assert {a["name"] for a in record["artifacts"]} >= {"map.pgm", "trajectory.kitti"}


def test_webhook_hosts_outside_the_allow_list_are_refused(
    alice: SlamClient, drive_dataset: dict[str, Any]
) -> None:
    for url in ("http://10.1.2.3/hook", "http://localhost:9/x", "file:///etc/passwd"):
        with pytest.raises(Exception) as caught:
            alice.create_job(str(drive_dataset["id"]), PARAMS, webhook_url=url)
        assert getattr(caught.value, "status", None) == 422, url
        assert "webhook_url" in str(caught.value)


def test_job_record_keeps_every_effective_parameter(
    finished_job: tuple[dict[str, Any], Receiver],
) -> None:
    job, _ = finished_job
    # the profile 'auto' picked at ingest (a generated car drive) is applied and named
    assert job["params"] == RunParams(**PARAMS, profile="car").model_dump(mode="json")
    assert job["params"]["texture"]["resolution"] == 0.1  # a default, not set by the client


def test_job_log_is_paged(alice: SlamClient, finished_job: tuple[dict[str, Any], Receiver]) -> None:
    job, _ = finished_job
    whole = alice.log(job["id"], limit=1000)
    assert whole["count"] == len(whole["data"]) >= 4  # 2 slam chunks, texture, render
    assert [e["stage"] for e in whole["data"]][-1] == "render"
    page = alice.log(job["id"], skip=1, limit=2)
    assert page["count"] == whole["count"] and page["data"] == whole["data"][1:3]


def test_all_artifacts_in_one_zip_and_head(
    api_url: str, alice: SlamClient, finished_job: tuple[dict[str, Any], Receiver]
) -> None:
    job, _ = finished_job
    artifacts = alice.artifacts(job["id"])
    auth = {"Authorization": f"Bearer {KEYS['alice']}"}
    response = httpx.get(f"{api_url}/v1/jobs/{job['id']}/artifacts.zip", headers=auth)
    assert response.status_code == 200 and response.headers["content-type"] == "application/zip"
    with zipfile.ZipFile(io.BytesIO(response.content)) as zf:
        assert zf.testzip() is None
        members = {n: hashlib.sha256(zf.read(n)).hexdigest() for n in zf.namelist()}
    assert members == {a["name"]: a["sha256"] for a in artifacts}
    entry = next(a for a in artifacts if a["name"] == "map.yaml")
    head = httpx.head(f"{api_url}/v1/jobs/{job['id']}/artifacts/map.yaml", headers=auth)
    assert head.status_code == 200 and head.content == b""
    assert int(head.headers["content-length"]) == entry["size"]
    other = httpx.head(f"{api_url}/v1/jobs/{job['id']}/artifacts/nothing.txt", headers=auth)
    assert other.status_code == 404


def test_request_id_is_echoed_and_logged_as_json(
    api_url: str, api_server: ApiServer, finished_job: tuple[dict[str, Any], Receiver]
) -> None:
    job, _ = finished_job
    auth = {"Authorization": f"Bearer {KEYS['alice']}", "X-Request-ID": "trace-42.a"}
    response = httpx.get(f"{api_url}/v1/jobs/{job['id']}", headers=auth)
    assert response.headers["x-request-id"] == "trace-42.a"
    generated = httpx.get(f"{api_url}/healthz").headers["x-request-id"]
    assert len(generated) == 32 and int(generated, 16) >= 0
    assert (
        httpx.get(f"{api_url}/healthz", headers={"X-Request-ID": "bad id\x7f"}).headers[
            "x-request-id"
        ]
        != "bad id\x7f"
    )
    time.sleep(0.2)
    lines = [
        json.loads(x) for x in api_server.log_path.read_text().splitlines() if x.startswith("{")
    ]
    mine = [e for e in lines if e.get("request_id") == "trace-42.a"]
    assert mine and mine[-1]["job_id"] == job["id"] and mine[-1]["status"] == 200


def test_worker_logs_are_json_with_the_job_id(
    shared_worker: Worker, finished_job: tuple[dict[str, Any], Receiver]
) -> None:
    job, _ = finished_job
    text = shared_worker.log_path.read_text(errors="replace")
    records = [json.loads(x) for x in text.splitlines() if x.startswith("{")]
    assert any(r.get("job_id") == job["id"] and r.get("stage") for r in records)
    assert any(r.get("job_id") == job["id"] and r.get("task") == "webhook" for r in records)


def test_metrics_cover_requests_and_jobs(
    api_url: str, finished_job: tuple[dict[str, Any], Receiver]
) -> None:
    httpx.get(f"{api_url}/healthz")
    text = httpx.get(f"{api_url}/metrics").text
    assert 'http_requests_total{handler="/healthz",method="GET",status="2xx"}' in text
    assert 'http_request_duration_seconds_bucket{handler="/v1/jobs/{job_id}"' in text
    finished = [
        x for x in text.splitlines() if x.startswith('slam_jobs_finished_total{state="succeeded"}')
    ]
    assert finished and float(finished[0].split()[-1]) >= 1
    assert 'slam_jobs{state="running"}' in text and "slam_queue_depth " in text
    assert 'slam_step_duration_seconds_count{stage="slam"}' in text
    scans = [x for x in text.splitlines() if x.startswith("slam_scans_processed_total ")]
    assert scans and float(scans[0].split()[-1]) >= PARAMS["max_scans"]


def test_one_version_everywhere(api_url: str) -> None:
    assert httpx.get(f"{api_url}/healthz").json()["version"] == __version__
    assert httpx.get(f"{api_url}/openapi.json").json()["info"]["version"] == __version__
    out = subprocess.run(
        [str(PYTHON), "-m", "slam_core", "--version"], capture_output=True, text=True, cwd=REPO
    )
    assert out.returncode == 0 and out.stdout.strip() == f"slam {__version__}"


def _resolve(spec: dict[str, Any], schema: dict[str, Any]) -> dict[str, Any]:
    ref = schema.get("$ref")
    return spec["components"]["schemas"][ref.rsplit("/", 1)[1]] if ref else schema


def test_every_request_body_example_is_accepted(api_url: str) -> None:
    """Posting each JSON body example of the spec gets a 2xx or a documented 4xx (the
    example's dataset does not exist: 404), never a 422 for its own example."""
    spec = httpx.get(f"{api_url}/openapi.json").json()
    auth = {"Authorization": f"Bearer {KEYS['alice']}"}
    tried = 0
    for path, operations in spec["paths"].items():
        for method, op in operations.items():
            content = (op.get("requestBody") or {}).get("content", {})
            if "application/json" not in content:
                continue
            examples = _resolve(spec, content["application/json"]["schema"]).get("examples")
            assert examples, f"{method.upper()} {path} has no example"
            for example in examples:
                response = httpx.request(method, f"{api_url}{path}", json=example, headers=auth)
                tried += 1
                assert response.status_code != 422, (path, response.text)
                assert response.status_code < 300 or str(response.status_code) in op["responses"]
    assert tried >= 2
