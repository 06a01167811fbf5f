"""A full disk under the API: a clear 507, nothing stored before is lost, and the service
works again once space is freed. The storage root is a real tmpfs of a few megabytes
(mounting needs root: elsewhere the test is skipped and says why)."""

from __future__ import annotations

import os
import subprocess
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from svc_harness import KEYS, ApiServer, RedisServer, process_env

from service.client import ApiError, SlamClient, pack_dataset
from service.errors import STORAGE_FULL_DETAIL
from slam_core.io.dataset import GROUND_TRUTH_FILE
from slam_core.synth import generate_drive


@pytest.fixture(scope="module")
def small_disk(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, Path]]:
    """(drive, mount point): a tmpfs that holds one dataset's archive and unpacked tree at
    once (a commit unpacks beside the archive) with half a tree to spare, so a second
    dataset does not fit beside the first."""
    root = tmp_path_factory.mktemp("storage-full")
    drive = root / "drive"
    generate_drive(drive, 8.0, seed=4)
    archive = pack_dataset(drive, root / "drive.tar.gz").stat().st_size
    tree = sum(p.stat().st_size for p in drive.rglob("*") if p.is_file())
    size = archive + tree + tree // 2
    mount = root / "disk"
    mount.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root")
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mount)],
        capture_output=True,
        text=True,
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield drive, mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], capture_output=True)


@pytest.fixture(scope="module")
def full_api(
    small_disk: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory
) -> Iterator[str]:
    _, mount = small_disk
    root = tmp_path_factory.mktemp("storage-full-servers")
    redis_server = RedisServer(root / "redis")
    redis_server.start()
    env = process_env(redis_server.url, mount / "storage", KEYS["alice"], TMPDIR=str(root))
    api = ApiServer(env, root / "uvicorn.log")
    api.start()
    try:
        yield api.url
    finally:
        api.stop()
        redis_server.stop()


def test_a_full_disk_is_a_507_and_what_was_stored_survives(
    small_disk: tuple[Path, Path], full_api: str
) -> None:
    drive, _ = small_disk
    client = SlamClient(full_api, KEYS["alice"], retries=2)
    first = client.upload(drive, name="first")
    truth = (drive / GROUND_TRUTH_FILE).read_bytes()

    with pytest.raises(ApiError) as refused:
        client.upload(drive, name="second")
    assert refused.value.status == 507
    assert refused.value.detail == STORAGE_FULL_DETAIL

    # The first dataset is listed and its files read back byte for byte.
    assert [d["id"] for d in client.datasets()] == [first["id"]]
    got = httpx.get(
        f"{full_api}/v1/datasets/{first['id']}/{GROUND_TRUTH_FILE}",
        headers={"Authorization": f"Bearer {KEYS['alice']}"},
    )
    assert got.status_code == 200 and got.content == truth

    # Space freed: the same upload goes through, without restarting anything.
    client.delete_dataset(first["id"])
    again = client.upload(drive, name="again")
    assert [d["id"] for d in client.datasets()] == [again["id"]]
