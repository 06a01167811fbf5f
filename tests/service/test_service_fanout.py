"""The texture stage fanned out over real worker processes: two workers share the parts,
one is SIGKILLed mid-stage, and the artefacts are byte-identical to a one-worker job and
to ``run_slam`` (the summary differs only in timings)."""

from __future__ import annotations

import hashlib
import json
import time
import zipfile
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import redis
from svc_harness import Worker

from service.client import SlamClient
from service.storage import sha256_file

pytestmark = pytest.mark.slow

PARAMS = {"particles": 20, "seed": 3, "frame_every": 800}
VOLATILE = {"timings_s", "scans_per_second", "peak_memory_mb"}


@pytest.fixture(scope="module")
def stereo_drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from slam_core.synth import SynthConfig, generate_drive

    out = tmp_path_factory.mktemp("fanout") / "drive"
    generate_drive(out, 30.0, seed=4, config=SynthConfig(stereo_images=True))
    return out


def _digests(folder: Path) -> dict[str, str]:
    files = {p.name: sha256_file(p) for p in folder.iterdir() if p.is_file()}
    files.pop("summary.json", None)
    frames = folder / "frames.zip"
    if frames.is_file():
        files.pop("frames.zip")
        with zipfile.ZipFile(frames) as zf:
            files |= {n: hashlib.sha256(zf.read(n)).hexdigest() for n in sorted(zf.namelist())}
    return files


def _stable(path: Path) -> dict[str, Any]:
    summary = json.loads(path.read_text())
    summary = {k: v for k, v in summary.items() if k not in VOLATILE and k != "files"}
    summary["dataset"].pop("root", None)
    summary["map"].pop("bytes", None)
    summary["filter"].pop("map_bytes", None)
    return summary


def _wait(client: SlamClient, job_id: str, until: Callable[[dict[str, Any]], bool]) -> dict:
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        job = client.job(job_id)
        if until(job):
            return job
        assert job["state"] not in ("failed", "canceled"), job
        time.sleep(0.05)
    raise TimeoutError(client.job(job_id))


def test_two_workers_one_killed_mid_texture_give_the_bytes_of_one_worker_and_run_slam(
    alice: SlamClient,
    stereo_drive: Path,
    start_worker: Callable[[str], Worker],
    service_env: dict[str, str],
    tmp_path: Path,
) -> None:
    from slam_core.config import RunParams
    from slam_core.pipeline import run_slam

    dataset = alice.upload(stereo_drive, name="stereo")
    doomed, steady = start_worker("fan-doomed"), start_worker("fan-steady")
    job_id = str(alice.create_job(str(dataset["id"]), PARAMS, chunk_scans=1500)["id"])
    running = _wait(alice, job_id, lambda j: j["stage"] == "texture" and j["parts_done"] >= 2)
    assert running["parts_total"] >= 6 and running["parts_done"] < running["parts_total"]
    doomed.kill()  # main process and pool at once, mid-part: its message comes back later
    _wait(alice, job_id, lambda j: j["state"] == "succeeded")
    two = tmp_path / "two"
    alice.download(job_id, two)

    r = redis.Redis.from_url(service_env["SLAM_REDIS_URL"], decode_responses=True)
    log = [json.loads(x) for x in r.lrange(f"slam:job:{job_id}:chunks", 0, -1)]
    steps_done = int(json.loads(str(r.hget(f"slam:job:{job_id}", "steps_done"))))
    r.close()
    steps = Counter(e["step"] for e in log)
    assert sorted(steps) == list(range(steps_done)) and set(steps.values()) == {1}
    texture_workers = {e["worker"] for e in log if e["stage"] == "texture"}
    assert len(texture_workers) == 2  # both took parts before the kill

    steady.stop()
    start_worker("fan-alone")
    alone_id = str(alice.create_job(str(dataset["id"]), PARAMS, chunk_scans=1500)["id"])
    _wait(alice, alone_id, lambda j: j["state"] == "succeeded")
    one = tmp_path / "one"
    alice.download(alone_id, one)

    reference = tmp_path / "reference"
    run_slam(stereo_drive, reference, RunParams(**PARAMS), progress=False)
    (reference / "frames.zip").unlink(missing_ok=True)
    ref = {p.name: sha256_file(p) for p in reference.iterdir() if p.is_file()}
    ref.pop("summary.json")
    ref |= {p.name: sha256_file(p) for p in sorted((reference / "frames").glob("*.png"))}
    assert "texture.npy" in ref and "occupancy_texture.png" in ref
    assert _digests(two) == _digests(one) == ref
    assert _stable(two / "summary.json") == _stable(one / "summary.json")
    assert _stable(two / "summary.json") == _stable(reference / "summary.json")
