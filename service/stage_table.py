"""The stages of a job, declared once: what the service, the queue, the tasks and the runner
are built from.

A row names the stage, the Celery task that runs its steps, its share of the progress bar,
the function in ``worker.stages`` that does one step (``handler``) and, for a stage whose
steps are independent parts sent to the workers at once, the function that counts them
(``planner``). The table lives here, beside the queue, because the service reads it (job
records, the first step sent by task name, progress) and must not import the numerical
core, which ``worker.stages`` does; the workers already depend on this package. Handlers are
therefore named, and ``worker.runner`` resolves the names once at import (a test checks
every row). Adding a stage is one row here and its handler in ``worker.stages``.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Stage:
    """One stage of a job.

    ``planner`` None: a chain of steps, one at a time under the job's lock, until the
    handler says the stage is done. Otherwise the planner gives the number of parts when
    the stage begins; the parts run at once on any workers, each under its own lock, and
    the stage ends when every part is done.
    """

    name: str
    task: str
    weight: float
    handler: str
    planner: str | None = None


STAGES: tuple[Stage, ...] = (
    Stage("slam", "slam.run_chunk", 0.6, "slam_chunk"),
    Stage("texture", "slam.texture_chunk", 0.3, "texture_part", planner="texture_plan"),
    Stage("render", "slam.render", 0.1, "render"),
)

BY_NAME: dict[str, Stage] = {s.name: s for s in STAGES}
DEFAULT_STAGES: tuple[str, ...] = tuple(s.name for s in STAGES)
STAGE_TASKS: dict[str, str] = {s.name: s.task for s in STAGES}
