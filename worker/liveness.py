"""The worker's liveness file, a cheap and honest healthcheck: ``test`` of the file's age.

A consumer bootstep: while the worker's consumer is connected to the broker, its main
process touches ``SLAM_LIVENESS_FILE`` every ``SLAM_LIVENESS_INTERVAL_S`` from the event
loop's timer (prefork pool: the loop that reads the broker and hands tasks to the pool
children), so a task running in a pool child does not stop the beat, while a hung main
process or a blocked loop does. The consumer stops its steps when the broker connection is
lost (and starts them again once it is back), and on shutdown: the file is removed then.
A killed worker leaves the file behind, unchanged, so a check must read its age, not its
existence. The old check (``celery inspect ping``) cost 5.5 s of CPU per call.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from celery import bootsteps

from service.settings import get_settings

log = logging.getLogger(__name__)


class LivenessFile(bootsteps.StartStopStep):
    """Touches the liveness file from the consumer's timer; off without a path."""

    requires = ("celery.worker.consumer.tasks:Tasks",)

    def __init__(self, parent: Any, **kwargs: Any) -> None:
        super().__init__(parent, **kwargs)
        settings = get_settings()
        self.path: Path | None = settings.liveness_file
        self.interval_s = settings.liveness_interval_s
        self.enabled = self.path is not None
        self._entry: Any = None
        self._failing = False

    def start(self, parent: Any) -> None:
        self._beat(parent)  # at once, so `up --wait` need not wait one interval
        self._entry = parent.timer.call_repeatedly(self.interval_s, self._beat, (parent,))

    def stop(self, parent: Any) -> None:
        if self._entry is not None:
            self._entry.cancel()
            self._entry = None
        if self.path is not None:
            self.path.unlink(missing_ok=True)

    shutdown = stop

    def _beat(self, parent: Any) -> None:
        connection = parent.connection
        if self.path is None or connection is None or not connection.connected:
            return
        try:
            self.path.touch()
        except OSError as exc:  # a read-only or full /tmp: say so once, keep the worker
            if not self._failing:
                log.warning("cannot touch the liveness file %s: %s", self.path, exc)
            self._failing = True
        else:
            self._failing = False
