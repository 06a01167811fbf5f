"""The compose stack for the deployment tests: built images, `up --wait`, torn down with
its volumes afterwards, also when a test fails.

Needs a Docker engine with Compose v2. Outside CI a missing engine skips these tests; in CI
(CI=true) it fails them. ``scripts/docker_env.sh`` sets the engine up on these machines and
``scripts/test.sh`` runs it when CI=true or SLAM_COMPOSE_TESTS=1.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from compose_harness import DRIVE_SECONDS, JOB_PARAMS, Stack, docker_ready, new_stack


@pytest.fixture(scope="session")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    reason = docker_ready()
    if reason:
        if os.environ.get("CI") == "true":
            pytest.fail(f"compose tests are required in CI: {reason}")
        pytest.skip(reason)
    stack = new_stack()
    stack.compose("down", "-v", "--remove-orphans", check=False)
    try:
        stack.build()
        stack.wait_healthy()
        yield stack
    finally:
        logs = stack.compose("logs", "--no-color", "--tail", "200", check=False, timeout=120)
        (tmp_path_factory.getbasetemp() / "compose.log").write_text(logs)
        stack.compose("down", "-v", "--remove-orphans", check=False, timeout=300)
        stack.client.close()


@pytest.fixture(scope="session")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from slam_core.synth import generate_drive

    out = tmp_path_factory.mktemp("compose-drive") / "drive"
    generate_drive(out, DRIVE_SECONDS, seed=21)
    return out


@pytest.fixture(scope="session")
def dataset(stack: Stack, drive: Path) -> dict[str, Any]:
    return stack.client.upload(drive)


@pytest.fixture(scope="session")
def reference(drive: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """SHA-256 of each artefact of an uninterrupted in-process run with the jobs' params."""
    from service.storage import sha256_file
    from slam_core.config import RunParams
    from slam_core.pipeline import run_slam

    out = tmp_path_factory.mktemp("compose-reference")
    run_slam(drive, out, RunParams(**JOB_PARAMS), progress=False)
    files = {p.name: sha256_file(p) for p in out.iterdir() if p.is_file()}
    files.pop("summary.json")  # holds timings
    frames = {p.name: sha256_file(p) for p in sorted((out / "frames").glob("*.png"))}
    return {"files": files, "frames": frames}
