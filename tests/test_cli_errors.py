"""The CLI as a user meets it: each mistake is one line and a documented exit status
(2 bad input, 3 server unreachable or refused, 1 only for a bug), never a traceback;
``--params FILE``, ``--version``, grouped help, the report after ``slam run``."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from slam_core import __version__

REPO = Path(__file__).resolve().parents[1]


def slam(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(REPO), "SLAM_API_KEY": "k"}
    env.pop("SLAM_DEBUG", None)
    return subprocess.run(
        [sys.executable, "-m", "slam_cli", *args],
        capture_output=True, text=True, timeout=timeout, env=env, cwd=REPO,
    )  # fmt: skip


def one_line_error(result: subprocess.CompletedProcess[str], code: int) -> str:
    assert result.returncode == code, (result.returncode, result.stderr)
    lines = [x for x in result.stderr.splitlines() if x.strip()]
    assert "Traceback" not in result.stderr
    assert len(lines) == 1, result.stderr
    return lines[0]


def test_version() -> None:
    result = slam("--version")
    assert result.returncode == 0 and result.stdout.strip() == f"slam {__version__}"


def test_out_under_a_file_is_one_line(small_dataset: Path, tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    line = one_line_error(slam("run", str(small_dataset), "--out", str(blocker / "r")), 2)
    assert line.startswith("slam run: error: --out ") and "a file is in the way" in line


def test_missing_dataset_is_one_line(tmp_path: Path) -> None:
    line = one_line_error(slam("run", str(tmp_path / "nothing"), "--out", str(tmp_path / "o")), 2)
    assert "nothing" in line


@pytest.mark.parametrize(
    ("name", "text", "expected"),
    [
        (
            "p.yaml",
            "particles: 0\n",
            "p.yaml: particles: Input should be greater than or equal to 1",
        ),
        ("p.yaml", "particles: 10\ntexture:\n  resolution: [\n", "p.yaml, line 4"),
        (
            "p.json",
            '{"particles": 10,\n "nope": 1}',
            "p.json: nope: Extra inputs are not permitted",
        ),
        ("p.json", '{"particles": 10,,}', "p.json, line 1: Expecting property name"),
        ("p.yaml", "- 1\n- 2\n", "expected a mapping"),
    ],
)
def test_bad_params_file_names_file_line_and_field(
    small_dataset: Path, tmp_path: Path, name: str, text: str, expected: str
) -> None:
    path = tmp_path / name
    path.write_text(text)
    line = one_line_error(
        slam("run", str(small_dataset), "--out", str(tmp_path / "o"), "--params", str(path)), 2
    )
    assert expected in line, line


def test_option_overrides_params_file_and_is_named(small_dataset: Path, tmp_path: Path) -> None:
    path = tmp_path / "p.yaml"
    path.write_text("particles: 10\nresolution: 0.5\n")
    line = one_line_error(
        slam("run", str(small_dataset), "--out", str(tmp_path / "o"), "--params", str(path),
             "--resolution", "-1"),
        2,
    )  # fmt: skip
    assert "--resolution: Input should be greater than 0" in line


def test_run_with_params_file_ends_with_a_report(small_dataset: Path, tmp_path: Path) -> None:
    import json

    path = tmp_path / "p.json"
    path.write_text(json.dumps({"particles": 5, "max_scans": 60, "frame_every": 0}))
    out = tmp_path / "o"
    result = slam("run", str(small_dataset), "--out", str(out), "--params", str(path),
                  "--seed", "4")  # fmt: skip
    assert result.returncode == 0, result.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["params"]["particles"] == 5 and summary["params"]["seed"] == 4
    report = result.stdout
    assert "60 scans in" in report and "no ground truth" in report
    assert f"files in {out}" in report and "map.yaml" in report and "{}" not in report


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_unreachable_server_shows_retries_and_stops_in_bounded_time() -> None:
    port = _free_port()
    began = time.monotonic()
    result = slam("jobs", "--server", f"http://127.0.0.1:{port}", "--retries", "2")
    elapsed = time.monotonic() - began
    assert result.returncode == 3, result.stderr
    assert "Traceback" not in result.stderr
    line = result.stderr.strip().splitlines()[-1]
    assert line.startswith("slam jobs: error: server unreachable") and "refused" in line
    assert elapsed < 30


def test_status_retries_are_shown(tmp_path: Path) -> None:
    port = _free_port()
    result = slam("status", "job_x", "--server", f"http://127.0.0.1:{port}", "--retries", "2",
                  "--retry-budget", "5")  # fmt: skip
    assert result.returncode == 3
    lines = result.stderr.strip().splitlines()
    assert [x for x in lines if "retry" in x] == [
        f"slam status: http://127.0.0.1:{port}: connection refused; retry 1/2 in 0.5 s",
        f"slam status: http://127.0.0.1:{port}: connection refused; retry 2/2 in 1.0 s",
    ]
    assert "3 tries" in lines[-1]


def test_client_usage_errors_are_exit_2(small_dataset: Path) -> None:
    env_free = slam("submit", str(small_dataset), "--key", "", "--server", "http://x")
    assert "no API key" in one_line_error(env_free, 2)
    assert "give a URL" in one_line_error(slam("jobs", "--server", "localhost:8000"), 2)


def test_help_is_grouped_with_readable_metavars() -> None:
    text = slam("run", "--help").stdout
    for title in ("input:", "filter:", "map:", "texture:", "output:"):
        assert f"\n{title}" in text, title
    assert "--texture-resolution FLOAT" in text and "__" not in text
    assert "exit status:" in text
