from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from slam_core.cli import main
from slam_core.io.tum import read_tum, write_tum
from slam_core.trajectory import Trajectory


def test_info_reports_counts_and_rates(
    small_dataset: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["info", str(small_dataset)]) == 0
    facts = json.loads(capsys.readouterr().out)
    assert facts["lidar"] == {
        "scans": 399,
        "beams": 286,
        "rate_hz": 100.0,
        "valid_return_fraction": pytest.approx(0.9406, abs=1e-3),
        "empty_scans": 0,
    }
    assert facts["fog"]["rate_hz"] == 1000.0
    assert facts["odometry_path_length_m"] == pytest.approx(20.0, abs=0.01)


def test_deadreckon_writes_tum_and_plot(small_dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "o"
    assert main(["deadreckon", str(small_dataset), "--out", str(out)]) == 0
    traj = read_tum(out / "dead_reckoning.tum")
    assert len(traj) == 401
    assert traj.poses[-1] == pytest.approx([19.4709, 3.9470, 0.4], abs=5e-3)
    assert (out / "dead_reckoning.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_eval_prints_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    t = 10**18 + np.arange(100, dtype=np.int64) * 10**7
    ref = Trajectory(t, np.column_stack([np.arange(100.0), np.zeros(100), np.zeros(100)]))
    est = Trajectory(t, ref.poses + [0.0, 0.5, 0.0])
    write_tum(tmp_path / "ref.tum", ref)
    write_tum(tmp_path / "est.tum", est)
    assert main(["eval", str(tmp_path / "est.tum"), str(tmp_path / "ref.tum"), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["raw"]["rmse"] == pytest.approx(0.5)
    assert result["aligned"]["rmse"] == pytest.approx(0.0, abs=1e-6)
    assert result["rpe"] is None  # 99 m of path: shorter than one 100 m pair


def test_eval_reports_relative_pose_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # 400 m straight; the estimate runs 1 % long: 1 m per 100 m, whatever the alignment
    t = 10**18 + np.arange(401, dtype=np.int64) * 10**8
    x = np.arange(401.0)
    ref = Trajectory(t, np.column_stack([x, np.zeros(401), np.zeros(401)]))
    est = Trajectory(t, np.column_stack([1.01 * x, np.zeros(401), np.zeros(401)]))
    write_tum(tmp_path / "ref.tum", ref)
    write_tum(tmp_path / "est.tum", est)
    assert main(["eval", str(tmp_path / "est.tum"), str(tmp_path / "ref.tum"), "--json"]) == 0
    rpe = json.loads(capsys.readouterr().out)["rpe"]
    assert rpe["translation_pct"] == pytest.approx(1.0, abs=1e-6) and rpe["pairs"] >= 3
    assert main(["eval", str(tmp_path / "est.tum"), str(tmp_path / "ref.tum")]) == 0
    assert "RPE per 100 m: translation 1.000 %" in capsys.readouterr().out


def test_bad_dataset_is_a_clear_error_not_a_traceback(small_dataset: Path) -> None:
    (small_dataset / "sensor_data" / "fog.csv").unlink()
    proc = subprocess.run(
        [sys.executable, "-m", "slam_core", "info", str(small_dataset)],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    assert "fog.csv: missing sensor file" in proc.stderr
    assert "Traceback" not in proc.stderr
