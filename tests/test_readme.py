"""The README stays true: its parameter table is the model's, its commands exist."""

from __future__ import annotations

import importlib.util
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_parameter_table_matches_run_params() -> None:
    spec = importlib.util.spec_from_file_location("params_table", REPO / "scripts/params_table.py")
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    readme = (REPO / "README.md").read_text()
    start = readme.index(module.START) + len(module.START)
    shown = readme[start : readme.index(module.END)].strip()
    assert shown == module.table(), (
        "README parameter table is stale: scripts/params_table.py --write"
    )


def test_the_two_commands_exist() -> None:
    readme = (REPO / "README.md").read_text()
    for script in ("scripts/demo.sh", "scripts/test.sh"):
        assert f"bash {script}" in readme and (REPO / script).is_file()
    assert "bash scripts/test.sh" in (REPO / ".ci/run").read_text()
