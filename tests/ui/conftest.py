"""Fixtures of the web page tests: real Redis, the API under uvicorn, one Celery worker, and
a real headless Chromium (Debian's ``chromium``) driven by Playwright.

Playwright's own browser download is not used: the tests launch the system Chromium by
path. Screenshots go to ``tests/_screens/`` (ignored by git, kept as CI artefacts).
"""

from __future__ import annotations

import os
import shutil
import sys
import tarfile
from collections.abc import Iterator
from pathlib import Path

import pytest

# The service tests' process harness (redis-server, uvicorn, celery worker) is reused as
# is; its folder is not a package, so it is put on the path here.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "service"))
from svc_harness import KEYS, ApiServer, RedisServer, Worker  # noqa: E402

from service.client import SlamClient  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
SCREENS = REPO / "tests" / "_screens"
CHUNK_SCANS = 200
DRIVE_SECONDS = 15.0
DRIVE_SEED = 21


def chromium_path() -> str:
    for name in ("chromium", "chromium-browser"):
        found = shutil.which(name)
        if found:
            return found
    pytest.fail("chromium is not installed (apt-get install -y chromium)")


@pytest.fixture(scope="session")
def ui_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("ui-service")


@pytest.fixture(scope="session")
def ui_env(ui_root: Path) -> Iterator[dict[str, str]]:
    if shutil.which("redis-server") is None:
        pytest.fail("redis-server is not installed (apt-get install redis-server)")
    server = RedisServer(ui_root / "redis")
    server.start()
    storage = ui_root / "storage"
    storage.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("SLAM_")}
    env.update(
        {
            "SLAM_REDIS_URL": server.url,
            "SLAM_STORAGE_ROOT": str(storage),
            "SLAM_API_KEYS": ",".join(KEYS.values()),
            "SLAM_CHUNK_SCANS": str(CHUNK_SCANS),
            # Small parts, so even the small test drive is uploaded in several.
            "SLAM_MAX_PART_BYTES": str(256 << 10),
            "SLAM_LOCK_TTL_S": "6",
            "SLAM_SWEEP_INTERVAL_S": "1",
            "PYTHONUNBUFFERED": "1",
        }
    )
    yield env
    server.stop()


@pytest.fixture(scope="session")
def api_url(ui_env: dict[str, str], ui_root: Path) -> Iterator[str]:
    server = ApiServer(ui_env, ui_root / "uvicorn.log")
    server.start()
    yield server.url
    server.stop()


@pytest.fixture(scope="session")
def worker(ui_env: dict[str, str], ui_root: Path) -> Iterator[Worker]:
    running = Worker("ui", ui_env, ui_root).start()
    yield running
    running.stop()


@pytest.fixture(scope="session")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short generated drive without stereo images (fast), with ground truth."""
    from slam_core.synth import generate_drive

    out = tmp_path_factory.mktemp("ui-drive") / "drive"
    generate_drive(out, DRIVE_SECONDS, DRIVE_SEED)
    return out


@pytest.fixture(scope="session")
def drive_archive(drive: Path) -> Path:
    archive = drive.parent / "drive.tar.gz"
    with tarfile.open(archive, "w:gz") as tar:
        tar.add(drive, arcname="drive")
    return archive


@pytest.fixture(scope="session")
def alice_dataset(api_url: str, drive: Path) -> dict[str, object]:
    """The drive uploaded for alice through the API (tests that do not test the upload)."""
    with SlamClient(api_url, KEYS["alice"]) as client:
        return client.upload(drive, name="alice-drive")


@pytest.fixture(scope="session")
def browser() -> Iterator[object]:
    from playwright.sync_api import sync_playwright

    SCREENS.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as playwright:
        launched = playwright.chromium.launch(
            executable_path=chromium_path(), args=["--no-sandbox", "--disable-dev-shm-usage"]
        )
        yield launched
        launched.close()
