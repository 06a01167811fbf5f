"""The task bodies called directly (no Celery), with a real Redis and a real storage root.

The queue is replaced by one that records what would be sent, so each test can deliver
steps in any order, twice, or not at all, as a broker might after crashes.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Any

import pytest
from svc_harness import RedisServer

from service.jobs_store import JobStore, redis_client
from service.queue import TaskQueue
from service.settings import Settings
from service.storage import Storage, sha256_file
from worker import runner, stages
from worker.runner import LockBusy, WorkerContext, advance_job


class RecordingQueue(TaskQueue):
    """Records what is sent; the broker holds every step sent until a test drops it."""

    def __init__(self) -> None:
        self.sent: list[tuple[str, str, int]] = []
        self.broker: set[tuple[str, int]] = set()

    def send_step(self, stage: str, job_id: str, step: int, countdown: float | None = None) -> None:
        self.sent.append((stage, job_id, step))
        self.broker.add((job_id, step))

    def steps_in_broker(self) -> set[tuple[str, int]] | None:
        return set(self.broker)


@pytest.fixture
def ctx(redis_server: RedisServer, tmp_path: Path) -> WorkerContext:
    settings = Settings(
        redis_url=redis_server.url, storage_root=tmp_path / "storage", lock_ttl_s=3.0
    )
    storage = Storage(settings.storage_root)
    storage.ensure_layout()
    return WorkerContext(
        settings=settings,
        storage=storage,
        jobs=JobStore(redis_client(settings.redis_url)),
        queue=RecordingQueue(),
    )


@pytest.fixture
def job(ctx: WorkerContext, drive: Path) -> dict[str, Any]:
    shutil.copytree(drive, ctx.storage.dataset_data("ds_runner"))
    return ctx.jobs.create(
        owner="tester",
        dataset_id="ds_runner",
        params={"particles": 20, "seed": 3, "max_scans": 1000},
        chunk_scans=400,
    )


def _sent(ctx: WorkerContext) -> list[tuple[str, str, int]]:
    assert isinstance(ctx.queue, RecordingQueue)
    return ctx.queue.sent


def _run_all(
    ctx: WorkerContext, job_id: str, step: int | list[int] = 0, reverse: bool = False
) -> dict[str, Any]:
    """Deliver step ``step`` (or these steps) and then every message sent, in order (the
    parts of a fanned-out stage in reverse order with ``reverse``), until none is left."""
    delivered = len(_sent(ctx))
    pending = list(step) if isinstance(step, list) else [step]
    while pending:
        advance_job(ctx, job_id, pending.pop(0))
        fresh = [n for _, j, n in _sent(ctx)[delivered:] if j == job_id]
        delivered = len(_sent(ctx))
        pending += fresh[::-1] if reverse else fresh
    record = ctx.jobs.get(job_id)
    assert record is not None
    return record


def test_steps_run_to_success_and_clean_up(ctx: WorkerContext, job: dict[str, Any]) -> None:
    record = _run_all(ctx, job["id"])
    assert record["state"] == "succeeded"
    assert (record["scans_done"], record["scans_total"]) == (1000, 1000)
    assert (record["chunks_done"], record["chunks_total"]) == (3, 3)
    assert [s for s, _, _ in _sent(ctx)] == ["slam", "slam", "texture", "render"]
    assert not ctx.storage.checkpoint_dir(job["id"]).exists()
    names = {a["name"] for a in record["artifacts"]}
    assert {"occupancy.png", "occupancy.npy", "trajectory.tum", "summary.json"} <= names
    for entry in record["artifacts"]:
        path = ctx.storage.artifact_path(job["id"], entry["name"])
        assert sha256_file(path) == entry["sha256"]
        assert path.stat().st_size == entry["size"]


def test_duplicate_and_early_steps_are_dropped(ctx: WorkerContext, job: dict[str, Any]) -> None:
    assert advance_job(ctx, job["id"], 0) == "advanced"
    assert advance_job(ctx, job["id"], 0) == "duplicate"
    assert advance_job(ctx, job["id"], 5) == "ahead"
    record = ctx.jobs.get(job["id"])
    assert record is not None and record["steps_done"] == 1
    assert len(ctx.jobs.chunk_log(job["id"])) == 1


def test_a_lost_send_is_repaired_by_the_redelivered_step(
    ctx: WorkerContext, job: dict[str, Any]
) -> None:
    assert advance_job(ctx, job["id"], 0) == "advanced"
    # As if the worker died after committing step 0 but before sending step 1.
    ctx.jobs.update(job["id"], enqueued_step=0)
    _sent(ctx).clear()
    assert advance_job(ctx, job["id"], 0) == "duplicate-resent"
    assert _sent(ctx) == [("slam", job["id"], 1)]


def test_checkpoint_saved_but_not_committed_is_reused(
    ctx: WorkerContext, job: dict[str, Any], tmp_path: Path
) -> None:
    """A kill between saving the checkpoint and committing the step loses nothing."""
    assert advance_job(ctx, job["id"], 0) == "advanced"
    record = ctx.jobs.get(job["id"])
    assert record is not None
    stages.slam_chunk(ctx, record)  # step 1's work, then "killed" before the commit
    saved = ctx.storage.latest_checkpoint(job["id"])
    assert saved is not None and saved.name == "state-000000800.npz"
    assert advance_job(ctx, job["id"], 1) == "advanced"
    assert ctx.storage.latest_checkpoint(job["id"]) == saved  # not run a second time
    final = _run_all(ctx, job["id"], 2)
    assert final["state"] == "succeeded" and final["scans_done"] == 1000

    # Same artefacts as a job that never stopped.
    other = ctx.jobs.create(
        owner="tester", dataset_id="ds_runner", params=job["params"], chunk_scans=400
    )
    clean = _run_all(ctx, other["id"])
    digests = {a["name"]: a["sha256"] for a in clean["artifacts"] if a["name"] != "summary.json"}
    assert digests == {
        a["name"]: a["sha256"] for a in final["artifacts"] if a["name"] != "summary.json"
    }


def test_a_held_lock_makes_the_step_wait(ctx: WorkerContext, job: dict[str, Any]) -> None:
    token = ctx.jobs.acquire_lock(job["id"], 5.0)
    assert token is not None
    with pytest.raises(LockBusy):
        advance_job(ctx, job["id"], 0)
    ctx.jobs.release_lock(job["id"], token)
    assert advance_job(ctx, job["id"], 0) == "advanced"


def test_cancel_request_is_honoured_at_the_next_step(
    ctx: WorkerContext, job: dict[str, Any]
) -> None:
    assert advance_job(ctx, job["id"], 0) == "advanced"
    assert ctx.storage.checkpoint_dir(job["id"]).exists()
    ctx.jobs.update(job["id"], cancel_requested=True)
    assert advance_job(ctx, job["id"], 1) == "canceled"
    record = ctx.jobs.get(job["id"])
    assert record is not None and record["state"] == "canceled"
    assert not ctx.storage.checkpoint_dir(job["id"]).exists()
    assert advance_job(ctx, job["id"], 1) == "finished"


def test_a_failing_stage_fails_the_job_with_its_message(
    ctx: WorkerContext, job: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    def broken(ctx: WorkerContext, job: dict[str, Any]) -> runner.StepResult:
        raise ValueError("the lidar is on fire")

    monkeypatch.setitem(runner.HANDLERS, "slam", broken)
    assert advance_job(ctx, job["id"], 0) == "failed"
    record = ctx.jobs.get(job["id"])
    assert record is not None
    assert record["state"] == "failed"
    assert record["error"] == "slam failed: the lidar is on fire"
    assert record["finished_at"] is not None


def test_a_deleted_job_is_cleaned_up_by_its_late_step(
    ctx: WorkerContext, job: dict[str, Any]
) -> None:
    ctx.storage.job_dir(job["id"]).mkdir(parents=True)
    ctx.jobs.delete(job)
    assert advance_job(ctx, job["id"], 0) == "deleted"
    assert not ctx.storage.job_dir(job["id"]).exists()


def test_sweeper_resends_the_step_of_a_stalled_job_only(
    ctx: WorkerContext, job: dict[str, Any]
) -> None:
    from worker.sweeper import sweep_stalled

    assert advance_job(ctx, job["id"], 0) == "advanced"
    _sent(ctx).clear()
    assert sweep_stalled(ctx, stall_after_s=60) == []  # fresh: left alone
    ctx.jobs.update(job["id"], updated_at="2000-01-01T00:00:00.000+00:00")
    token = ctx.jobs.acquire_lock(job["id"], 5.0)
    assert token is not None
    assert sweep_stalled(ctx, stall_after_s=60) == []  # a step holds the lock
    ctx.jobs.release_lock(job["id"], token)
    assert sweep_stalled(ctx, stall_after_s=60) == [job["id"]]
    assert _sent(ctx) == [("slam", job["id"], 1)]
    assert sweep_stalled(ctx, stall_after_s=60) == []  # touched: not again at once
    # The re-sent step and the original one: one runs, the other is a duplicate.
    assert advance_job(ctx, job["id"], 1) == "advanced"
    assert advance_job(ctx, job["id"], 1) == "duplicate"
    ctx.jobs.update(job["id"], state="canceled")
    assert job["id"] not in ctx.jobs.active_ids()


def test_sweeper_resends_a_step_lost_from_the_broker_within_a_sweep_interval(
    ctx: WorkerContext, job: dict[str, Any]
) -> None:
    """Sent, not running, and neither queued nor taken (a broker restart between a
    worker's pop and its record): re-sent once it was missing for a sweep interval, long
    before the stall period."""
    from worker.sweeper import sweep_stalled

    assert isinstance(ctx.queue, RecordingQueue)
    ctx.settings.sweep_interval_s = 0.3
    assert advance_job(ctx, job["id"], 0) == "advanced"
    _sent(ctx).clear()
    ctx.queue.broker.discard((job["id"], 1))  # step 1's message lost
    assert job["id"] not in sweep_stalled(ctx, stall_after_s=600)  # seen missing once
    token = ctx.jobs.acquire_lock(job["id"], 5.0)
    assert token is not None
    time.sleep(0.35)
    assert job["id"] not in sweep_stalled(ctx, stall_after_s=600)  # locked: it is running
    ctx.jobs.release_lock(job["id"], token)
    assert job["id"] not in sweep_stalled(ctx, stall_after_s=600)  # missing afresh
    time.sleep(0.35)
    assert job["id"] in sweep_stalled(ctx, stall_after_s=600)
    assert [m for m in _sent(ctx) if m[1] == job["id"]] == [("slam", job["id"], 1)]
    assert job["id"] not in sweep_stalled(ctx, stall_after_s=600)  # held again
    final = _run_all(ctx, job["id"], 1)
    assert final["state"] == "succeeded"
    # a queued message is not lost, however long it waits
    other = ctx.jobs.create(owner="t", dataset_id="ds_runner", params={}, chunk_scans=400)
    ctx.queue.send_step("slam", other["id"], 0)
    time.sleep(0.35)
    assert other["id"] not in sweep_stalled(ctx, stall_after_s=600)
    assert other["id"] not in sweep_stalled(ctx, stall_after_s=600)
    ctx.jobs.update(other["id"], state="canceled")


def test_steps_in_broker_reads_the_queue_and_the_taken_messages(redis_server: RedisServer) -> None:
    """The real broker: a step is held while queued and while taken and not acknowledged;
    an acknowledged one and a webhook message are not steps held."""
    queue = TaskQueue.from_settings(Settings(redis_url=redis_server.url, queue_name="held"))
    try:
        assert queue.steps_in_broker() == set()
        queue.send_step("slam", "job_a", 3)
        queue.send_step("texture", "job_a", 5, countdown=30.0)
        queue.send_webhook("job_b", 1)
        assert queue.steps_in_broker() == {("job_a", 3), ("job_a", 5)}
        with queue.app.connection_for_read() as conn:
            taken = conn.SimpleQueue("held")
            message = taken.get(timeout=5)  # popped and recorded as unacknowledged
            assert message.headers["argsrepr"] == "['job_a', 3]"
            assert queue.steps_in_broker() == {("job_a", 3), ("job_a", 5)}
            message.ack()
            assert queue.steps_in_broker() == {("job_a", 5)}
            taken.close()
    finally:
        queue.close()


@pytest.fixture(scope="session")
def stereo_drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from slam_core.synth import SynthConfig, generate_drive

    out = tmp_path_factory.mktemp("stereo") / "drive"
    generate_drive(out, 32.0, seed=4, config=SynthConfig(stereo_images=True))
    return out


def test_texture_parts_fan_out_and_merge_to_the_bytes_of_run_slam(
    ctx: WorkerContext, stereo_drive: Path, tmp_path: Path
) -> None:
    """The slam stage's last step sends every texture part at once. Delivered in reverse
    order, one part run as by a worker killed after writing its checkpoint, one delivered
    twice: the texture, frames and video still equal those of ``run_slam``, each step is
    committed once, and the final result was computed once."""
    import zipfile

    from slam_core.config import RunParams
    from slam_core.pipeline import run_slam

    ctx.settings.texture_part_pairs = 8
    params = {"particles": 20, "seed": 3, "frame_every": 400}
    shutil.copytree(stereo_drive, ctx.storage.dataset_data("ds_stereo"))
    weights = {"slam": 1.0, "texture": 1.0, "render": 1.0}
    job = ctx.jobs.create(
        owner="tester", dataset_id="ds_stereo", params=params, chunk_scans=1000,
        stage_weights=weights,
    )  # fmt: skip
    step = 0
    while (record := ctx.jobs.get(job["id"])) is not None and record["stage"] != "texture":
        assert advance_job(ctx, job["id"], step) == "advanced"
        step += 1
    parts = record["parts_total"]
    assert parts >= 3 and record["steps_done"] == record["stage_step0"] == step
    assert [n for s, _, n in _sent(ctx) if s == "texture"] == list(range(step, step + parts))
    stages.texture_part(ctx, record, 1)  # part 1's work, then "killed" before the marker
    assert advance_job(ctx, job["id"], step + 1) == "part-done"
    moved = ctx.jobs.get(job["id"])
    assert moved is not None  # a part moves the stage's accounts and the ETA
    assert moved["stage_progress"]["texture"] == pytest.approx(1 / parts, abs=1e-6)
    assert moved["stage_seconds"]["texture"] > 0 and moved["eta_s"] is not None
    _sent(ctx).clear()
    # A duplicate of a done part re-sends the parts neither done nor running (harmless
    # duplicates of queued ones; it repairs lost messages), never the done one.
    assert advance_job(ctx, job["id"], step + 1) == "duplicate-resent"
    resent = [n for _, _, n in _sent(ctx)]
    assert step + 1 not in resent and sorted(resent) == [
        n for n in range(step, step + parts) if n != step + 1
    ]
    final = _run_all(ctx, job["id"], resent[::-1], reverse=True)
    assert final["state"] == "succeeded", final
    log = ctx.jobs.chunk_log(job["id"])
    assert sorted(e["step"] for e in log) == list(range(final["steps_done"]))

    reference = tmp_path / "reference"
    summary = run_slam(stereo_drive, reference, RunParams(**params), progress=False)
    assert summary["texture"]["metrics"]["coverage"] > 0.3
    names = {a["name"] for a in final["artifacts"]}
    assert {
        "texture.png",
        "texture.npy",
        "occupancy_texture.png",
        "slam.mp4",
        "frames.zip",
    } <= names
    for name in (
        "texture.npy", "texture.png", "occupancy.npy", "trajectory.tum", "slam.mp4",
        "occupancy.png", "occupancy_texture.png", "map.pgm", "map.yaml", "trajectory.kitti",
        "points.ply",
    ):  # fmt: skip
        assert sha256_file(ctx.storage.artifact_path(job["id"], name)) == sha256_file(
            reference / name
        ), name
    with zipfile.ZipFile(ctx.storage.artifact_path(job["id"], "frames.zip")) as zf:
        assert sorted(zf.namelist()) == sorted(p.name for p in (reference / "frames").iterdir())
    job_summary = json.loads(ctx.storage.artifact_path(job["id"], "summary.json").read_text())
    assert job_summary["texture"] == summary["texture"]
    timings = job_summary["timings_s"]
    assert {"engine", "frames", "backend", "texture", "texture_wall", "render"} <= set(timings)
    assert timings["engine"] < timings["total"]


def _at_texture_parts(
    ctx: WorkerContext, drive: Path, dataset_id: str
) -> tuple[dict[str, Any], int, int]:
    """A job of 10-pair texture parts run through its SLAM stage: the job, its first part's
    step and the number of parts."""
    ctx.settings.texture_part_pairs = 10
    shutil.copytree(drive, ctx.storage.dataset_data(dataset_id))
    job = ctx.jobs.create(
        owner="tester", dataset_id=dataset_id, params={"particles": 10, "frame_every": 0},
        chunk_scans=2000,
    )  # fmt: skip
    assert advance_job(ctx, job["id"], 0) == "advanced"
    assert advance_job(ctx, job["id"], 1) == "advanced"
    record = ctx.jobs.get(job["id"])
    assert record is not None and record["stage"] == "texture"
    return job, int(record["stage_step0"]), int(record["parts_total"])


def test_a_lost_part_message_is_resent_by_the_sweepers_duplicate(
    ctx: WorkerContext, stereo_drive: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A part message lost between broker and worker: the stall sweeper re-sends step
    ``steps_done`` (part 0, done), whose duplicate re-sends the lost part; the final
    result was computed by one step only."""
    from worker.sweeper import sweep_stalled

    calls: list[int] = []
    real = stages.final_result

    def counted(engine: Any, params: Any) -> Any:
        calls.append(engine.scans_done)
        return real(engine, params)

    monkeypatch.setattr(stages, "final_result", counted)
    job, s0, parts = _at_texture_parts(ctx, stereo_drive, "ds_lost")
    for n in range(s0, s0 + parts - 1):  # the last part's message is lost
        advance_job(ctx, job["id"], n)
    _sent(ctx).clear()
    ctx.jobs.update(job["id"], updated_at="2000-01-01T00:00:00.000+00:00")
    assert job["id"] in sweep_stalled(ctx, stall_after_s=60)  # (other tests' jobs too)
    assert [m for m in _sent(ctx) if m[1] == job["id"]] == [("texture", job["id"], s0)]
    assert advance_job(ctx, job["id"], s0) == "duplicate-resent"
    assert _sent(ctx)[-1] == ("texture", job["id"], s0 + parts - 1)
    final = _run_all(ctx, job["id"], s0 + parts - 1)
    assert final["state"] == "succeeded"
    assert calls == [final["scans_done"]]  # once, at the slam -> texture boundary


def test_a_part_lost_from_the_broker_is_resent_itself(
    ctx: WorkerContext, stereo_drive: Path
) -> None:
    """In a fanned-out stage the lost rule re-sends the lost part's own step (not part 0),
    and a running part (its lock held) is not taken for lost."""
    from worker.sweeper import sweep_stalled

    assert isinstance(ctx.queue, RecordingQueue)
    ctx.settings.sweep_interval_s = 0.3
    job, s0, parts = _at_texture_parts(ctx, stereo_drive, "ds_lost_part")
    assert parts >= 3
    advance_job(ctx, job["id"], s0)
    running = ctx.jobs.acquire_lock(runner.part_lock_id(job["id"], s0 + 1), 30.0)
    assert running is not None
    ctx.queue.broker -= {(job["id"], s0 + 1), (job["id"], s0 + 2)}
    _sent(ctx).clear()
    assert job["id"] not in sweep_stalled(ctx, stall_after_s=600)
    time.sleep(0.35)
    assert job["id"] in sweep_stalled(ctx, stall_after_s=600)
    assert [m for m in _sent(ctx) if m[1] == job["id"]] == [("texture", job["id"], s0 + 2)]
    ctx.jobs.release_lock(runner.part_lock_id(job["id"], s0 + 1), running)
    final = _run_all(ctx, job["id"], [s0 + n for n in range(1, parts)])
    assert final["state"] == "succeeded"


def test_the_stage_table_builds_the_queue_the_tasks_and_the_runner() -> None:
    from service.queue import STAGE_TASKS
    from service.stage_table import DEFAULT_STAGES, STAGES
    from worker.app import celery_app
    from worker.tasks import TASKS

    assert tuple(s.name for s in STAGES) == DEFAULT_STAGES
    for stage in STAGES:
        assert STAGE_TASKS[stage.name] == stage.task
        assert TASKS[stage.name].name == stage.task and stage.task in celery_app.tasks
        assert callable(runner.HANDLERS[stage.name])
        assert (stage.name in runner.PLANNERS) == (stage.planner is not None)


def test_loop_closure_job_in_chunks_matches_run_slam(ctx: WorkerContext, tmp_path: Path) -> None:
    """A CARMEN log with ``loop_closure``: the worker runs the filter in chunks, the back end
    at the end (``backend.final_result``), and its trajectory and map equal ``run_slam``'s."""
    from shared_paths import CARMEN

    from slam_core.config import RunParams
    from slam_core.pipeline import run_slam

    log = CARMEN / "aces-corrected.log.gz"
    params = {
        "resolution": 0.05, "min_range": 0.1, "max_range": 40.0, "update_distance": 0.0,
        "update_yaw": 0.0, "yaw_offsets": 10, "yaw_step_deg": 0.3, "yaw_sigma_deg": 2.0,
        "offset_sigma": 0.15, "correlation": "field", "field_sigma": 0.2, "loop_closure": True,
        "particles": 30, "frame_every": 0,
    }  # fmt: skip
    data = ctx.storage.dataset_data("ds_carmen")
    data.mkdir(parents=True)
    shutil.copy(log, data / log.name)
    # the whole log (440 scans): its first loops come after about 250 scans
    job = ctx.jobs.create(owner="tester", dataset_id="ds_carmen", params=params, chunk_scans=110)
    final = _run_all(ctx, job["id"])
    assert final["state"] == "succeeded", final
    # four slam chunks of 110 scans: steps 1-3 are sent (step 0 is this test's call)
    assert [s for s, _, _ in _sent(ctx)].count("slam") == 3
    reference = tmp_path / "reference"
    summary = run_slam(log, reference, RunParams(**params), progress=False)
    assert summary["filter"]["loop_closure"]["loops_active"] > 0
    for name in ("trajectory.tum", "occupancy.npy", "occupancy.png"):
        assert sha256_file(ctx.storage.artifact_path(job["id"], name)) == sha256_file(
            reference / name
        ), name
