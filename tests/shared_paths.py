"""Where the shared data lives: ``../shared`` beside the repository (or $SLAM_SHARED)."""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("SLAM_SHARED", REPO.parent / "shared"))
REAL_PARAM = SHARED / "data" / "kaist" / "param"
CARMEN = SHARED / "data" / "carmen"
