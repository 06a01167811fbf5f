"""Behaviour unchanged: every artefact of ``slam run`` and of a chunked job, byte for byte.

The SHA-256 of each artefact was recorded in ``tests/data/golden_artifacts.json`` from the
code before the structure work of session 4 (issue 12); a refactoring that changes any
byte of any artefact fails here. ``summary.json`` is compared without its wall-clock
fields (timings, scans per second, peak memory) and the dataset's temporary path; frames
are compared one by one (``frames.zip`` member by member). Regenerate the reference only
for an intended change of results:
``SLAM_WRITE_GOLDEN=1 pytest tests/service/test_golden_artifacts.py``.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from svc_harness import RedisServer

from service.jobs_store import JobStore, redis_client
from service.queue import TaskQueue
from service.settings import Settings
from service.storage import Storage
from worker.runner import WorkerContext, advance_job

pytestmark = pytest.mark.slow

GOLDEN = Path(__file__).resolve().parents[1] / "data" / "golden_artifacts.json"
# Wall-clock figures of summary.json, left out of its digest.
VOLATILE = {"timings_s", "scans_per_second", "peak_memory_mb"}
# One run per path through the core: the default observation model with texture, and the
# likelihood field with systematic resampling and the pose-graph back end.
RUNS: dict[str, dict[str, Any]] = {
    "run_known_texture": {"particles": 20, "seed": 3, "max_scans": 1000},
    "run_field_loops": {
        "particles": 20,
        "seed": 5,
        "max_scans": 1200,
        "correlation": "field",
        "resampling": "systematic",
        "loop_closure": True,
        "frame_every": 300,
        "texture": {"enabled": False},
    },
}
JOB_PARAMS = {"particles": 20, "seed": 3, "max_scans": 1000, "frame_every": 400}


class _RecordingQueue(TaskQueue):
    def __init__(self) -> None:
        self.sent: list[tuple[str, str, int]] = []

    def send_step(self, stage: str, job_id: str, step: int, countdown: float | None = None) -> None:
        self.sent.append((stage, job_id, step))


@pytest.fixture(scope="module")
def stereo_drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from slam_core.synth import SynthConfig, generate_drive

    out = tmp_path_factory.mktemp("golden") / "drive"
    generate_drive(out, 20.0, seed=4, config=SynthConfig(stereo_images=True))
    return out


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _without_clock(node: Any) -> Any:
    """The summary without wall-clock figures (``seconds*`` keys, e.g. the back end's)."""
    if isinstance(node, dict):
        return {
            k: _without_clock(v)
            for k, v in node.items()
            if k not in VOLATILE and not k.startswith("seconds")
        }
    return [_without_clock(v) for v in node] if isinstance(node, list) else node


def _rounded(node: Any) -> Any:
    """Floats to 7 significant digits: the statistics of summary.json (N_eff, trajectory
    errors) go through BLAS and SIMD math whose kernel numpy picks per CPU, so they differ
    in the last bits from machine to machine while the trajectory and map are the same
    bytes (measured: OPENBLAS_CORETYPE=Sandybridge against Haswell, relative 1e-12)."""
    if isinstance(node, float):
        return float(f"{node:.7g}")
    if isinstance(node, dict):
        return {k: _rounded(v) for k, v in node.items()}
    return [_rounded(v) for v in node] if isinstance(node, list) else node


def _stable_summary(path: Path) -> str:
    summary = _rounded(_without_clock(json.loads(path.read_text())))
    summary["dataset"].pop("root", None)
    return _sha(json.dumps(summary, sort_keys=True).encode())


def _digests(folder: Path) -> dict[str, str]:
    """Name -> SHA-256 of every file under ``folder`` (zip members by name)."""
    out: dict[str, str] = {}
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        name = path.relative_to(folder).as_posix()
        if name == ".manifest.json":
            continue  # the job's list of artefact digests, summary.json's timings included
        if name == "summary.json":
            out[name] = _stable_summary(path)
        elif path.suffix == ".zip":
            with zipfile.ZipFile(path) as zf:
                for member in sorted(zf.namelist()):
                    out[f"{name}/{member}"] = _sha(zf.read(member))
        else:
            out[name] = _sha(path.read_bytes())
    return out


def _check(key: str, digests: dict[str, str]) -> None:
    if os.environ.get("SLAM_WRITE_GOLDEN") == "1":
        stored = json.loads(GOLDEN.read_text()) if GOLDEN.is_file() else {}
        stored[key] = digests
        GOLDEN.parent.mkdir(parents=True, exist_ok=True)
        GOLDEN.write_text(json.dumps(stored, indent=1, sort_keys=True) + "\n")
        pytest.skip(f"wrote the reference of {key}")
    expected = json.loads(GOLDEN.read_text())[key]
    assert sorted(digests) == sorted(expected), "a different set of artefacts"
    changed = [name for name in expected if digests[name] != expected[name]]
    assert not changed, f"artefacts whose bytes changed: {changed}"


def test_drive_is_the_recorded_one(stereo_drive: Path) -> None:
    """The input itself: a changed generator would make every other comparison moot."""
    digests = _digests(stereo_drive)
    digests.pop("synth.json")  # holds the generator's stage timings
    _check("drive", digests)


@pytest.mark.parametrize("name", sorted(RUNS))
def test_slam_run_artifacts_are_unchanged(name: str, stereo_drive: Path, tmp_path: Path) -> None:
    params = tmp_path / "params.json"
    params.write_text(json.dumps(RUNS[name]))
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "slam_core", "run", str(stereo_drive), "--out", str(out)]
    subprocess.run([*cmd, "--params", str(params), "--quiet"], check=True)
    _check(name, _digests(out))


@pytest.fixture
def ctx(redis_server: RedisServer, tmp_path: Path) -> Iterator[WorkerContext]:
    settings = Settings(
        redis_url=redis_server.url,
        storage_root=tmp_path / "storage",
        texture_part_pairs=4,
    )
    storage = Storage(settings.storage_root)
    storage.ensure_layout()
    yield WorkerContext(
        settings=settings,
        storage=storage,
        jobs=JobStore(redis_client(settings.redis_url)),
        queue=_RecordingQueue(),
    )


def test_chunked_job_artifacts_are_unchanged(ctx: WorkerContext, stereo_drive: Path) -> None:
    shutil.copytree(stereo_drive, ctx.storage.dataset_data("ds_golden"))
    job = ctx.jobs.create(
        owner="tester", dataset_id="ds_golden", params=JOB_PARAMS, chunk_scans=300
    )
    queue = ctx.queue
    assert isinstance(queue, _RecordingQueue)
    pending, delivered = [0], 0
    while pending:
        advance_job(ctx, job["id"], pending.pop(0))
        pending += [n for _, j, n in queue.sent[delivered:] if j == job["id"]]
        delivered = len(queue.sent)
    record = ctx.jobs.get(job["id"])
    assert record is not None and record["state"] == "succeeded", record
    assert record["chunks_total"] == 4
    _check("job_chunked", _digests(ctx.storage.artifacts_dir(job["id"])))
