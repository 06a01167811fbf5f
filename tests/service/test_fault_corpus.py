"""Fault injection, bad input: over 500 malformed requests against the real API.

Archives, dataset files, camera YAML, JSON bodies and parameters, uploads, headers,
ranges, names and other keys' ids. Every answer must be a 4xx (or a success where the
input is merely odd) with a JSON ``detail`` string: never a 5xx; nothing may be written
outside the storage root, nothing left in its ``tmp/``, and the keep-alive connection
must survive every refusal.
"""

from __future__ import annotations

import io
import json
import shutil
import socket
import zipfile
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from fault_corpus import (
    OK_OR_REFUSED,
    Case,
    archive_cases,
    dataset_edits,
    job_bodies,
    tiny_dataset,
    zip_of,
)
from svc_harness import KEYS

from service.client import SlamClient
from slam_core.errors import ArchiveError
from slam_core.io.archive import unpack_archive

OCTET = {"Content-Type": "application/octet-stream"}
MUST_REFUSE = (
    "truncated",
    "garbage",
    "-cut-",
    "method-",
    "encrypt",
    "then",
    "duplicate",
    "long-",
    "dotdot",
    "absolute",
    "link",
    "bomb",
    "many",
    "huge",
    "size-lie",
)
JSON = {"Content-Type": "application/json"}


def _files_outside(root: Path, storage_root: Path) -> set[Path]:
    return {
        p
        for p in root.rglob("*")
        if p.is_file()
        and storage_root not in p.parents
        and p.suffix != ".log"
        and "redis" not in p.parts
    }


@pytest.fixture(scope="module")
def tiny(drive: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_dataset(drive, tmp_path_factory.mktemp("tiny") / "tiny")


@pytest.fixture(scope="module")
def tiny_job(api_url: str, tiny: Path, shared_worker: object) -> dict[str, object]:
    """A finished job on the tiny dataset (for range and artefact-name cases)."""
    with SlamClient(api_url, KEYS["alice"]) as client:
        dataset = client.upload(tiny, name="tiny")
        job = client.create_job(str(dataset["id"]), {"particles": 10, "seed": 1})
        return {"dataset": dataset, "job": client.wait(str(job["id"]), timeout_s=300)}


def _cases(tiny: Path, tmp: Path, tiny_job: dict[str, object], api_url: str) -> Iterator[Case]:
    dataset = tiny_job["dataset"]
    job = tiny_job["job"]
    assert isinstance(dataset, dict) and isinstance(job, dict)
    for name, blob in archive_cases(tiny):
        # Broken in a way the checks must see (checksums, trailers, methods, clashes): 422.
        must_refuse = any(w in name for w in MUST_REFUSE)
        allowed = frozenset({422}) if must_refuse else OK_OR_REFUSED
        yield Case("archive", name, "POST", "/v1/datasets", blob, OCTET, allowed=allowed)
    for name, edit in dataset_edits():
        copy = tmp / name
        shutil.copytree(tiny, copy)
        edit(copy)
        blob = zip_of(copy)
        yield Case("dataset", name, "POST", "/v1/datasets", blob, OCTET, allowed=OK_OR_REFUSED)
    for name, raw in job_bodies(str(dataset["id"])):
        yield Case("json", name, "POST", "/v1/jobs", raw, JSON)
    yield from _upload_cases()
    yield from _header_cases(str(job["id"]))
    yield from _name_cases(str(job["id"]))
    yield from _other_key_cases(str(dataset["id"]), str(job["id"]))


def _upload_cases() -> Iterator[Case]:
    path = "/v1/datasets/uploads"
    for label, raw in (
        ("size-zero", b'{"size": 0}'),
        ("size-negative", b'{"size": -1}'),
        ("size-string", b'{"size": "10"}'),
        ("size-bool", b'{"size": true}'),
        ("size-float", b'{"size": 1.5}'),
        ("size-inf", b'{"size": 1e400}'),
        ("size-nan", b'{"size": NaN}'),
        ("size-huge", b'{"size": 100000000000000000000000}'),
        ("sha-short", b'{"size": 5, "sha256": "abc"}'),
        ("sha-upper", b'{"size": 5, "sha256": "' + b"A" * 64 + b'"}'),
        ("name-empty", b'{"size": 5, "name": ""}'),
        ("name-long", b'{"size": 5, "name": "' + b"n" * 300 + b'"}'),
        ("name-surrogate", b'{"size": 5, "name": "\\udc80"}'),
        ("extra-field", b'{"size": 5, "priority": 1}'),
        ("no-body", b""),
    ):
        yield Case("upload", label, "POST", path, raw, JSON)
    for bad in ("x", "up_" + "a" * 70, "..", "up_%00", "up_\u00e9"):
        # ("..": the client normalises the path, so it may reach a listing: 200 is fine.)
        yield Case("upload", f"get-{bad[:8]}", "GET", f"{path}/{bad}", allowed=OK_OR_REFUSED)
        yield Case("upload", f"put-{bad[:8]}", "PUT", f"{path}/{bad}/parts", b"x", OCTET)
        yield Case("upload", f"commit-{bad[:8]}", "POST", f"{path}/{bad}/commit")
        yield Case("upload", f"delete-{bad[:8]}", "DELETE", f"{path}/{bad}")


def _header_cases(job_id: str) -> Iterator[Case]:
    for label, value in (
        ("cl-text", "abc"),
        ("cl-negative", "-1"),
        ("cl-huge", "9" * 30),
    ):
        headers = {**OCTET, "Content-Length": value}
        yield Case("header", label, "POST", "/v1/datasets", b"x", headers, raw=True)
    for label, auth in (
        ("auth-none", ""),
        ("auth-basic", "Basic YTpi"),
        ("auth-bearer-empty", "Bearer"),
        ("auth-wrong", "Bearer nope"),
        ("auth-long", "Bearer " + "k" * 4000),
    ):
        yield Case("header", label, "GET", "/v1/datasets", headers={"Authorization": auth}, who="")
    yield Case("header", "head-too-big", "GET", "/v1/jobs", headers={"X-Pad": "p" * 20_000})
    yield Case(
        "header", "json-wrong-type", "POST", "/v1/jobs", b"a=b", {"Content-Type": "text/plain"}
    )
    art = f"/v1/jobs/{job_id}/artifacts/summary.json"
    for rng in (
        "bytes=abc",
        "bytes=5-1",
        "bytes=-0",
        "bytes=0-0,5-9,2-3",
        "bytes=99999999999-",
        "bytes=0-99999999999999999999",
        "items=0-1",
        "bytes=" + ",".join(f"{i}-{i}" for i in range(500)),
        "bytes=--5",
        "bytes= 1-2",
    ):
        yield Case("range", rng[:24], "GET", art, headers={"Range": rng}, allowed=OK_OR_REFUSED)


def _name_cases(job_id: str) -> Iterator[Case]:
    for label, name in (
        ("empty", ""),
        ("long", "n" * 201),
        ("control", "a\x01b"),
        ("nul", "a\x00b"),
    ):
        yield Case("name", f"dataset-{label}", "POST", "/v1/datasets", b"x", OCTET, {"name": name})
    for label, name in (
        ("dotdot", ".."),
        ("dotdot-enc", "%2e%2e"),
        ("dotdot-inside", "a..b"),
        ("hidden", ".env"),
        ("long-129", "a" * 129),
        ("long-257", "a" * 257),
        ("backslash", "a\\b"),
        ("unicode", "\u00e9t\u00e9.png"),
        ("space", "a b"),
        ("traversal", "..%2f..%2fetc%2fpasswd"),
    ):
        path = f"/v1/jobs/{job_id}/artifacts/{name}"
        yield Case("name", f"artifact-{label}", "GET", path, allowed=OK_OR_REFUSED)
    for bad in ("x" * 65, "job_\u00e9", "job%20x", "-", "a.b"):
        for suffix in ("", "/cancel", "/artifacts", "/preview"):
            method = "POST" if suffix == "/cancel" else "GET"
            yield Case("name", f"job-id-{bad[:6]}{suffix}", method, f"/v1/jobs/{bad}{suffix}")


def _other_key_cases(dataset_id: str, job_id: str) -> Iterator[Case]:
    for method, path in (
        ("GET", f"/v1/datasets/{dataset_id}"),
        ("DELETE", f"/v1/datasets/{dataset_id}"),
        ("GET", f"/v1/jobs/{job_id}"),
        ("POST", f"/v1/jobs/{job_id}/cancel"),
        ("DELETE", f"/v1/jobs/{job_id}"),
        ("GET", f"/v1/jobs/{job_id}/artifacts"),
        ("GET", f"/v1/jobs/{job_id}/artifacts/summary.json"),
        ("GET", f"/v1/jobs/{job_id}/preview"),
    ):
        yield Case(
            "other-key", f"{method}-{path[:20]}", method, path, who="bob", allowed=frozenset({404})
        )
    raw = f'{{"dataset_id": "{dataset_id}"}}'.encode()
    yield Case(
        "other-key",
        "job-on-alices-dataset",
        "POST",
        "/v1/jobs",
        raw,
        JSON,
        who="bob",
        allowed=frozenset({404}),
    )


def _send_raw(api_url: str, case: Case) -> tuple[int, bytes]:
    """For heads httpx would not send (a Content-Length that lies): one raw request."""
    url = httpx.URL(api_url)
    head = [f"{case.method} {case.path} HTTP/1.1", "Host: x", "Connection: close"]
    head += [f"Authorization: Bearer {KEYS[case.who]}"] if case.who else []
    head += [f"{k}: {v}" for k, v in case.headers.items()]
    with socket.create_connection((url.host, url.port), timeout=30) as sock:
        sock.sendall(("\r\n".join(head) + "\r\n\r\n").encode() + (case.content or b""))
        sock.shutdown(socket.SHUT_WR)
        answer = b""
        while chunk := sock.recv(65536):
            answer += chunk
    status = int(answer.split(b" ", 2)[1])
    return status, answer.partition(b"\r\n\r\n")[2]


def _detail_problem(body: bytes) -> str | None:
    try:
        detail = json.loads(body).get("detail")
    except (ValueError, AttributeError):
        return f"body is not a JSON object: {body[:200]!r}"
    return None if isinstance(detail, str) and detail else f"detail {detail!r}"


def _send(client: httpx.Client, case: Case) -> httpx.Response:
    headers = dict(case.headers)
    if case.who:
        headers.setdefault("Authorization", f"Bearer {KEYS[case.who]}")
    elif not headers.get("Authorization"):
        headers.pop("Authorization", None)
    request = client.build_request(
        case.method, case.path, content=case.content, headers=headers, params=case.params
    )
    if "Content-Length" in case.headers:
        request.headers["Content-Length"] = case.headers["Content-Length"]
    return client.send(request)


@pytest.mark.slow
def test_malformed_requests_get_4xx_never_5xx(
    api_url: str,
    tiny: Path,
    tiny_job: dict[str, object],
    storage_root: Path,
    service_root: Path,
    tmp_path: Path,
) -> None:
    before = _files_outside(service_root, storage_root)
    failures: list[str] = []
    counts: dict[str, int] = {}
    with httpx.Client(base_url=api_url, timeout=120) as client:
        for case in _cases(tiny, tmp_path, tiny_job, api_url):
            counts[case.group] = counts.get(case.group, 0) + 1
            try:
                if case.raw:
                    status, body = _send_raw(api_url, case)
                else:
                    response = _send(client, case)
                    status, body = response.status_code, response.content
            except httpx.HTTPError as exc:
                failures.append(f"{case.group}/{case.name}: {type(exc).__name__}: {exc}")
                continue
            if status not in case.allowed:
                failures.append(f"{case.group}/{case.name}: {status} {body[:300]!r}")
            elif status >= 400 and not (case.raw and status == 400 and b"{" not in body):
                # (uvicorn itself refuses a head h11 cannot parse, with a plain-text 400.)
                problem = _detail_problem(body)
                if problem:
                    failures.append(f"{case.group}/{case.name}: {problem}")
    total = sum(counts.values())
    print(f"fault corpus: {total} requests {counts}")
    assert total >= 500, counts
    assert not failures, f"{len(failures)} of {total} cases failed:\n" + "\n".join(failures[:60])
    assert _files_outside(service_root, storage_root) == before
    assert not [p for p in (storage_root / "tmp").rglob("*") if p.is_file()]
    assert httpx.get(f"{api_url}/readyz").status_code == 200


def test_keep_alive_survives_refusals(api_url: str) -> None:
    """Three refused requests and a good one on one connection, each answered."""
    url = httpx.URL(api_url)
    bad_json = b'{"dataset_id": NaN}'
    requests = [
        b"POST /v1/jobs HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer %s\r\n"
        b"Content-Type: application/json\r\nContent-Length: %d\r\n\r\n%s"
        % (KEYS["alice"].encode(), len(bad_json), bad_json),
        b"GET /v1/jobs/nope!/preview HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer %s\r\n\r\n"
        % KEYS["alice"].encode(),
        b"GET /v1/datasets HTTP/1.1\r\nHost: x\r\n\r\n",
        b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n",
    ]
    with socket.create_connection((url.host, url.port), timeout=10) as sock:
        stream = sock.makefile("rb")
        statuses = []
        for raw in requests:
            sock.sendall(raw)
            status_line = stream.readline().decode()
            statuses.append(int(status_line.split()[1]))
            length = 0
            while (line := stream.readline()) not in (b"\r\n", b""):
                name, _, value = line.decode().partition(":")
                if name.lower() == "content-length":
                    length = int(value)
                assert not (name.lower() == "connection" and "close" in value.lower()), statuses
            stream.read(length)
    assert statuses == [422, 422, 401, 200]


def test_a_flipped_byte_in_a_stored_zip_fails_its_crc(tiny: Path, tmp_path: Path) -> None:
    """The bytes of a stored zip are CRC-checked to the end: one flipped data byte fails."""
    blob = bytearray(zip_of(tiny, method=zipfile.ZIP_STORED))
    with zipfile.ZipFile(io.BytesIO(bytes(blob))) as zf:
        info = zf.getinfo("d/sensor_data/lidar.csv")
    at = info.header_offset + 30 + len(info.filename) + 100
    blob[at] ^= 0x01
    (tmp_path / "a.zip").write_bytes(bytes(blob))
    with pytest.raises(ArchiveError, match="CRC"):
        unpack_archive(tmp_path / "a.zip", tmp_path / "out")
    assert not (tmp_path / "out").exists()
