"""A benchmark run in a fresh Python process, so its timings, compiled kernels and peak
memory (``ru_maxrss``) are its own: the shared part of bench_slam.py, bench_search.py and
bench_trees.py."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any


def run_json_child(
    code: str,
    args: Sequence[str],
    failure: str,
    *,
    cwd: Path | None = None,
    env: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """Run ``python -c code *args`` (in ``cwd``, with ``env``; None: this process's) and
    return the JSON object its last line of output holds. A failed child ends this process
    with ``failure`` and the end of the child's stderr."""
    proc = subprocess.run(
        [sys.executable, "-c", code, *args],
        capture_output=True,
        text=True,
        env=env,
        cwd=cwd,
        check=False,
    )
    if proc.returncode != 0:
        raise SystemExit(f"{failure}:\n{proc.stderr[-3000:]}")
    return dict(json.loads(proc.stdout.strip().splitlines()[-1]))
