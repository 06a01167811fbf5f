"""A full disk under the service: the API answers a clear 507, a job fails saying so,
nothing stored before is lost, and both work again once space is freed. The storage root
is a real tmpfs, filled to the point wanted by a file (mounting needs root: elsewhere the
tests are skipped and say why)."""

from __future__ import annotations

import contextlib
import os
import subprocess
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
from svc_harness import JOB_PARAMS, KEYS, ApiServer, RedisServer, Worker, process_env, wait_until

from service.client import ApiError, SlamClient, pack_dataset
from service.errors import STORAGE_FULL_DETAIL
from slam_core.io.dataset import GROUND_TRUTH_FILE
from slam_core.synth import generate_drive


@dataclass(frozen=True)
class Disk:
    """The drive the tests upload, its archive's and unpacked tree's bytes, and the mount
    point of the small file system the service stores on."""

    drive: Path
    archive: int
    tree: int
    mount: Path

    def fill(self, leave: int) -> Path:
        """A file taking all of the room but ``leave`` bytes (a disk full to that point
        whatever the service stored before)."""
        filler = self.mount / "filler"
        with filler.open("wb") as fh, contextlib.suppress(OSError):
            while True:
                fh.write(b"\0" * (1 << 16))
                fh.flush()
        os.truncate(filler, max(0, filler.stat().st_size - leave))
        return filler


@pytest.fixture(scope="module")
def small_disk(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Disk]:
    """A 64 MB tmpfs (mounting it needs root: the test is skipped elsewhere, saying why)."""
    root = tmp_path_factory.mktemp("storage-full")
    drive = root / "drive"
    generate_drive(drive, 8.0, seed=4)
    archive = pack_dataset(drive, root / "drive.tar.gz").stat().st_size
    tree = sum(p.stat().st_size for p in drive.rglob("*") if p.is_file())
    mount = root / "disk"
    mount.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root")
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=64m", "tmpfs", str(mount)],
        capture_output=True,
        text=True,
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield Disk(drive, archive, tree, mount)
    finally:
        subprocess.run(["umount", "-l", str(mount)], capture_output=True)


@pytest.fixture(scope="module")
def full_api(
    small_disk: Disk, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[tuple[str, dict[str, str], Path]]:
    """(API url, the service's environment, a folder for logs)."""
    mount = small_disk.mount
    root = tmp_path_factory.mktemp("storage-full-servers")
    redis_server = RedisServer(root / "redis")
    redis_server.start()
    env = process_env(redis_server.url, mount / "storage", KEYS["alice"], TMPDIR=str(root))
    api = ApiServer(env, root / "uvicorn.log")
    api.start()
    try:
        yield api.url, env, root
    finally:
        api.stop()
        redis_server.stop()


def test_a_full_disk_is_a_507_and_what_was_stored_survives(
    small_disk: Disk, full_api: tuple[str, dict[str, str], Path]
) -> None:
    drive = small_disk.drive
    url = full_api[0]
    client = SlamClient(url, KEYS["alice"], retries=2)
    first = client.upload(drive, name="first")
    truth = (drive / GROUND_TRUTH_FILE).read_bytes()

    # Room for the second upload's archive but not for unpacking it: the commit fails.
    filler = small_disk.fill(small_disk.archive + small_disk.tree // 2)
    with pytest.raises(ApiError) as refused:
        client.upload(drive, name="second")
    assert refused.value.status == 507
    assert refused.value.detail == STORAGE_FULL_DETAIL

    # The first dataset is listed and its files read back byte for byte.
    assert [d["id"] for d in client.datasets()] == [first["id"]]
    got = httpx.get(
        f"{url}/v1/datasets/{first['id']}/{GROUND_TRUTH_FILE}",
        headers={"Authorization": f"Bearer {KEYS['alice']}"},
    )
    assert got.status_code == 200 and got.content == truth

    # Space freed: the same upload goes through, without restarting anything.
    filler.unlink()
    again = client.upload(drive, name="again")
    assert {d["id"] for d in client.datasets()} == {first["id"], again["id"]}


def test_a_job_on_a_full_disk_fails_saying_so_and_runs_once_space_is_freed(
    small_disk: Disk, full_api: tuple[str, dict[str, str], Path]
) -> None:
    url, env, logs = full_api
    client = SlamClient(url, KEYS["alice"], retries=2)
    for d in client.datasets():
        client.delete_dataset(d["id"])
    dataset = client.upload(small_disk.drive, name="job")
    worker = Worker("full", env, logs).start()
    try:
        filler = small_disk.fill(64 << 10)  # room for small records, not for a checkpoint
        job = client.create_job(dataset["id"], JOB_PARAMS)
        wait_until(lambda: client.job(job["id"])["state"] == "failed", 120, "the job to fail")
        failed = client.job(job["id"])
        assert "the storage is full; free space, then submit the job again" in failed["error"]
        assert "No space left on device" in failed["error"]

        filler.unlink()
        again = client.create_job(dataset["id"], JOB_PARAMS)
        done = ("succeeded", "failed", "cancelled")
        wait_until(lambda: client.job(again["id"])["state"] in done, 300, "the rerun")
        rerun = client.job(again["id"])
        assert rerun["state"] == "succeeded", rerun
    finally:
        worker.stop()
