"""A small Python client of the SLAM batch service.

    client = SlamClient("http://127.0.0.1:8000", key="...")
    dataset = client.upload("drive/")            # packs a folder, resumable upload
    job = client.create_job(dataset["id"], {"particles": 50})
    job = client.wait(job["id"])
    client.download(job["id"], "out/")

Uploads go in parts through the resumable endpoints: after a broken connection the client
asks the server how many bytes it has and continues from there. Downloads resume with
Range requests and are checked against the server's SHA-256.
"""

from __future__ import annotations

import os
import tarfile
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx

from service.storage import sha256_file
from slam_core import __version__

ProgressFn = Callable[[int, int], None]  # (bytes done, bytes total)
RetryFn = Callable[[str, int, float], None]  # (what went wrong, retry number, delay s)
TERMINAL = {"succeeded", "failed", "canceled"}


class Unreachable(Exception):
    """The server could not be reached (or kept failing) within the retry budget."""


def describe(exc: BaseException) -> str:
    """One line for a connection problem: 'connection refused', 'timed out', 'HTTP 503: ..'."""
    if isinstance(exc, httpx.ConnectError):
        text = str(exc) or "cannot connect"
        return "connection refused" if "refused" in text.lower() else text
    if isinstance(exc, httpx.TimeoutException):
        return "timed out"
    return str(exc) or type(exc).__name__


class ApiError(Exception):
    """The server answered with an error status; ``detail`` is its message."""

    def __init__(self, status: int, detail: str) -> None:
        super().__init__(f"HTTP {status}: {detail}")
        self.status = status
        self.detail = detail


def _detail(response: httpx.Response) -> str:
    try:
        body = response.json()
    except ValueError:
        return response.text[:500] or response.reason_phrase
    detail = body.get("detail", body) if isinstance(body, dict) else body
    if isinstance(detail, list):  # FastAPI validation errors: field and reason
        return "; ".join(
            f"{'.'.join(str(p) for p in e.get('loc', [])[1:]) or 'body'}: {e.get('msg')}"
            for e in detail
            if isinstance(e, dict)
        )
    return str(detail)


def pack_dataset(folder: Path, out: Path) -> Path:
    """A tar.gz of ``folder`` with the folder as its single top-level directory."""
    with tarfile.open(out, "w:gz", compresslevel=3) as tf:
        tf.add(folder, arcname=folder.name, recursive=True)
    return out


class SlamClient:
    def __init__(
        self,
        server: str,
        key: str,
        *,
        timeout: float = 60.0,
        part_bytes: int = 16 << 20,
        retries: int = 8,
        retry_budget_s: float = 60.0,
        on_retry: RetryFn | None = None,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        """``retries`` bounds the retries of one call, ``retry_budget_s`` the seconds all
        the waits between them add up to; ``on_retry`` hears of each before its wait."""
        self.server = server.rstrip("/")
        self.part_bytes = part_bytes
        self.retries = retries
        self.retry_budget_s = retry_budget_s
        self.on_retry = on_retry
        self.http = httpx.Client(
            base_url=self.server,
            headers={"Authorization": f"Bearer {key}", "User-Agent": f"slam-client/{__version__}"},
            timeout=httpx.Timeout(timeout, connect=5.0),
            transport=transport,
        )

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> SlamClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- plumbing --------------------------------------------------------------------------
    def _pause(self, attempt: int, exc: BaseException, started: float) -> None:
        """Wait before retry ``attempt + 1`` (0.5 s doubling to 10 s), or raise
        ``Unreachable`` when the retries or the time budget are spent."""
        delay = min(0.5 * 2**attempt, 10.0)
        spent = time.monotonic() - started
        if attempt >= self.retries or spent + delay > self.retry_budget_s:
            tries = attempt + 1
            raise Unreachable(
                f"{self.server}: {describe(exc)} ({tries} {'try' if tries == 1 else 'tries'} "
                f"in {spent:.0f} s)"
            ) from exc
        if self.on_retry is not None:
            self.on_retry(describe(exc), attempt + 1, delay)
        time.sleep(delay)

    def _call(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        response = self.http.request(method, path, **kwargs)
        if response.status_code >= 400:
            raise ApiError(response.status_code, _detail(response))
        return response

    def _json(self, method: str, path: str, **kwargs: Any) -> Any:
        return self._call(method, path, **kwargs).json()

    def _retrying(
        self, what: Callable[[], Any], retry_if: Callable[[ApiError], bool] | None = None
    ) -> Any:
        """Run ``what``, retrying on broken connections, 5xx but 507 (storage full) and
        ``retry_if``, with backoff."""
        started = time.monotonic()
        attempt = 0
        while True:
            try:
                return what()
            except httpx.TransportError as exc:
                self._pause(attempt, exc, started)
            except ApiError as exc:
                if exc.status == 507:  # storage full: waiting a few seconds does not help
                    raise
                if exc.status < 500 and not (retry_if is not None and retry_if(exc)):
                    raise
                self._pause(attempt, exc, started)
            attempt += 1

    # --- datasets ----------------------------------------------------------------------------
    @contextmanager
    def _archive_of(self, path: Path) -> Iterator[Path]:
        if path.is_file():
            yield path
            return
        with tempfile.TemporaryDirectory(prefix="slam-pack-") as tmp:
            yield pack_dataset(path, Path(tmp) / f"{path.name}.tar.gz")

    def upload(
        self, path: str | Path, *, name: str | None = None, progress: ProgressFn | None = None
    ) -> dict[str, Any]:
        """Upload a dataset folder (packed as tar.gz) or archive; returns the dataset."""
        path = Path(path)
        with self._archive_of(path) as archive:
            size = archive.stat().st_size
            digest = sha256_file(archive)
            upload = self._retrying(
                lambda: self._json(
                    "POST",
                    "/v1/datasets/uploads",
                    json={"name": name or path.name, "size": size, "sha256": digest},
                )
            )
            self._send_parts(archive, upload, progress)
            return self._commit(str(upload["id"]))

    def _commit(self, upload_id: str) -> dict[str, Any]:
        """Commit; retried on a lost answer (the server then returns the same dataset)."""
        path = f"/v1/datasets/uploads/{upload_id}/commit"
        return dict(
            self._retrying(
                lambda: self._json("POST", path, timeout=None),
                retry_if=lambda exc: exc.status == 409 and "busy" in exc.detail,
            )
        )

    def _send_parts(
        self, archive: Path, upload: dict[str, Any], progress: ProgressFn | None
    ) -> None:
        size = int(upload["size"])
        part = min(self.part_bytes, int(upload["max_part_bytes"]))
        offset = int(upload["offset"])
        failures = 0
        started = time.monotonic()
        with archive.open("rb") as fh:
            while offset < size:
                fh.seek(offset)
                chunk = fh.read(part)
                try:
                    state = self._json(
                        "PUT",
                        f"/v1/datasets/uploads/{upload['id']}/parts",
                        params={"offset": offset},
                        content=chunk,
                        headers={"Content-Type": "application/octet-stream"},
                    )
                    offset = int(state["offset"])
                    failures, started = 0, time.monotonic()
                except (httpx.TransportError, ApiError) as exc:
                    if isinstance(exc, ApiError) and (
                        exc.status == 507 or (exc.status != 409 and exc.status < 500)
                    ):
                        raise
                    self._pause(failures, exc, started)
                    failures += 1
                    # Ask the server where it stands: the part may have half arrived.
                    state = self._retrying(
                        lambda: self._json("GET", f"/v1/datasets/uploads/{upload['id']}")
                    )
                    offset = int(state["offset"])
                if progress is not None:
                    progress(offset, size)

    def datasets(self) -> list[dict[str, Any]]:
        return list(self._json("GET", "/v1/datasets", params={"limit": 1000})["data"])

    def dataset(self, dataset_id: str) -> dict[str, Any]:
        return dict(self._json("GET", f"/v1/datasets/{dataset_id}"))

    def delete_dataset(self, dataset_id: str) -> None:
        self._call("DELETE", f"/v1/datasets/{dataset_id}")

    # --- jobs ----------------------------------------------------------------------------
    def create_job(
        self,
        dataset_id: str,
        params: dict[str, Any] | None = None,
        *,
        chunk_scans: int | None = None,
        webhook_url: str | None = None,
    ) -> dict[str, Any]:
        body: dict[str, Any] = {"dataset_id": dataset_id, "params": params or {}}
        if chunk_scans is not None:
            body["chunk_scans"] = chunk_scans
        if webhook_url is not None:
            body["webhook_url"] = webhook_url
        return dict(self._json("POST", "/v1/jobs", json=body))

    def jobs(self, state: str | None = None) -> list[dict[str, Any]]:
        params: dict[str, Any] = {"limit": 1000}
        if state:
            params["state"] = state
        return list(self._json("GET", "/v1/jobs", params=params)["data"])

    def job(self, job_id: str) -> dict[str, Any]:
        return dict(self._retrying(lambda: self._json("GET", f"/v1/jobs/{job_id}")))

    def cancel(self, job_id: str) -> dict[str, Any]:
        return dict(self._json("POST", f"/v1/jobs/{job_id}/cancel"))

    def delete_job(self, job_id: str) -> None:
        self._call("DELETE", f"/v1/jobs/{job_id}")

    def wait(
        self,
        job_id: str,
        *,
        poll_s: float = 1.0,
        timeout_s: float | None = None,
        progress: Callable[[dict[str, Any]], None] | None = None,
    ) -> dict[str, Any]:
        """Poll until the job ends; returns its final record."""
        start = time.monotonic()
        while True:
            job = self.job(job_id)
            if progress is not None:
                progress(job)
            if job["state"] in TERMINAL:
                return job
            if timeout_s is not None and time.monotonic() - start > timeout_s:
                raise TimeoutError(f"job {job_id} still {job['state']} after {timeout_s} s")
            time.sleep(poll_s)

    # --- artefacts -------------------------------------------------------------------------
    def log(self, job_id: str, *, skip: int = 0, limit: int = 100) -> dict[str, Any]:
        """A page of the job's log: ``{"data": [...], "count": all entries}``."""
        return dict(
            self._json("GET", f"/v1/jobs/{job_id}/log", params={"skip": skip, "limit": limit})
        )

    def artifacts(self, job_id: str) -> list[dict[str, Any]]:
        return list(self._json("GET", f"/v1/jobs/{job_id}/artifacts")["data"])

    def download(
        self,
        job_id: str,
        out_dir: str | Path,
        *,
        names: list[str] | None = None,
        progress: ProgressFn | None = None,
    ) -> list[Path]:
        """Download the artefacts (all, or ``names``) into ``out_dir``; checked by SHA-256."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        entries = [a for a in self.artifacts(job_id) if names is None or a["name"] in names]
        total = sum(int(a["size"]) for a in entries)
        done = 0
        paths = []
        for entry in entries:
            target = out / entry["name"]
            self._download_one(job_id, entry, target)
            done += int(entry["size"])
            if progress is not None:
                progress(done, total)
            paths.append(target)
        return paths

    def _download_one(self, job_id: str, entry: dict[str, Any], target: Path) -> None:
        partial = target.with_name(target.name + ".part")
        url = f"/v1/jobs/{job_id}/artifacts/{entry['name']}"
        started = time.monotonic()
        for attempt in range(self.retries + 1):
            have = partial.stat().st_size if partial.exists() else 0
            headers = {"Range": f"bytes={have}-"} if 0 < have < int(entry["size"]) else {}
            if have >= int(entry["size"]):
                break
            try:
                with self.http.stream("GET", url, headers=headers) as response:
                    if response.status_code >= 400:
                        response.read()
                        raise ApiError(response.status_code, _detail(response))
                    mode = "ab" if response.status_code == 206 else "wb"
                    with partial.open(mode) as fh:
                        for block in response.iter_bytes(1 << 20):
                            fh.write(block)
                break
            except httpx.TransportError as exc:
                self._pause(attempt, exc, started)
        digest = sha256_file(partial)
        if digest != entry["sha256"]:
            partial.unlink(missing_ok=True)
            raise ApiError(0, f"{entry['name']}: checksum mismatch after download")
        os.replace(partial, target)
