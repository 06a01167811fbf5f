"""The import-linter contracts of pyproject.toml: kept by the code, and broken by an upward
import or a cycle (so the CI step ``lint-imports`` in scripts/test.sh would fail)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("slam_cli", "slam_core", "service", "worker")
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")


def _lint(root: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(root)}
    return subprocess.run(
        [str(LINT_IMPORTS), "--config", str(root / "pyproject.toml"), "--no-cache"],
        cwd=root,
        env=env,
        capture_output=True,
        text=True,
    )


@pytest.fixture
def copy(tmp_path: Path) -> Path:
    """The packages and pyproject.toml, without data or caches, to break on purpose."""
    for name in PACKAGES:
        shutil.copytree(
            REPO / name, tmp_path / name, ignore=shutil.ignore_patterns("__pycache__", "ui")
        )
    shutil.copy(REPO / "pyproject.toml", tmp_path)
    return tmp_path


def _append(path: Path, code: str) -> None:
    path.write_text(path.read_text() + "\n\n" + code + "\n")


def test_the_contracts_are_kept() -> None:
    result = _lint(REPO)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "0 broken" in result.stdout


@pytest.mark.parametrize(
    ("module", "code", "contract"),
    [
        # The core reaching up into the service, even from inside a function.
        (
            "slam_core/grid.py",
            "def _upward() -> None:\n    from service import storage  # noqa\n",
            "The entry point over the workers over the service over the core",
        ),
        # The service reaching into the workers.
        (
            "service/storage.py",
            "from worker import context  # noqa\n",
            "The entry point over the workers over the service over the core",
        ),
        # A numerical module importing the run (pipeline) or the generator.
        (
            "slam_core/motion.py",
            "def _upward() -> None:\n    from slam_core import pipeline  # noqa\n",
            "The core depends only downward",
        ),
        (
            "slam_core/io/convert.py",
            "from slam_core.synth import csvwrite  # noqa\n",
            "The core depends only downward",
        ),
        # A cycle between two worker modules.
        (
            "worker/context.py",
            "def _cycle() -> None:\n    from worker import runner  # noqa\n",
            "No import cycles",
        ),
    ],
)
def test_an_upward_import_or_a_cycle_breaks_a_contract(
    copy: Path, module: str, code: str, contract: str
) -> None:
    _append(copy / module, code)
    result = _lint(copy)
    assert result.returncode != 0
    broken = [line for line in result.stdout.splitlines() if line.endswith("BROKEN")]
    assert any(line.startswith(contract) for line in broken), result.stdout


def test_the_slam_entry_point_above_both_has_the_client_commands() -> None:
    """``slam`` (slam_cli) offers the core's and the client's commands; the core's own
    command line (``python -m slam_core``) only its own, since it cannot import the client."""

    def commands(module: str) -> str:
        out = subprocess.run(
            [sys.executable, "-m", module, "--help"], capture_output=True, text=True, cwd=REPO
        )
        assert out.returncode == 0, out.stderr
        return out.stdout

    full, core = commands("slam_cli"), commands("slam_core")
    for name in ("synth", "info", "run", "eval", "convert"):
        assert f"    {name} " in full and f"    {name} " in core
    for name in ("submit", "jobs", "status", "download"):
        assert f"    {name} " in full and f"    {name} " not in core
