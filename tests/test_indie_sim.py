"""The independent drive simulator (bench/indie_sim.py) writes a dataset the project loads,
with the rates, stamps, odometry and lidar geometry it claims."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import indie_sim  # noqa: E402

from slam_core.io.dataset import open_dataset  # noqa: E402


def test_blocks_drive_loads_and_is_plausible(tmp_path: Path) -> None:
    out = tmp_path / "drive"
    rec = indie_sim.simulate(out, world="blocks", duration=20.0, lidar_hz=20.0, seed=3)
    ds = open_dataset(out)
    assert json.loads((out / "indie.json").read_text())["rows"] == rec["rows"]

    # rows per rate: 100 Hz encoder, 1 kHz gyro, 20 Hz lidar over 20 s
    assert abs(len(ds.encoder_t) - 2000) <= 2
    assert abs(len(ds.fog_t) - 20000) <= 20
    assert abs(len(ds.lidar_t) - 400) <= 2
    for t in (ds.encoder_t, ds.fog_t, ds.lidar_t):
        assert t.dtype == np.int64 and np.all(np.diff(t) > 0)
    assert not np.array_equal(ds.lidar_t[:5] % 10_000_000, np.zeros(5))  # not on the encoder grid

    # ground truth: one pose per encoder stamp, starting at the origin
    gt = ds.ground_truth
    assert gt is not None and len(gt) == len(ds.encoder_t)
    assert np.array_equal(gt.t_ns, ds.encoder_t)
    assert np.allclose(gt.poses[0], 0.0, atol=1e-6)
    gt_len = float(np.sum(np.linalg.norm(np.diff(gt.xy, axis=0), axis=1)))
    assert 100.0 < gt_len < 220.0  # already moving, up to 10 m/s

    # the nominal encoder distance matches the true path within the wheel error (0.3 %)
    ticks = (ds.encoder_counts[-1] - ds.encoder_counts[0]).astype(float)
    enc_len = float(np.mean(ticks * np.array(ds.calibration.encoder.metres_per_tick)))
    assert abs(enc_len / gt_len - 1.0) < 0.003 + 0.0015

    # lidar: a good share of returns; the near-level side beams see facades across the street
    ranges = ds.lidar_ranges
    assert 0.3 < np.mean(ranges > 0) < 0.95
    angles = np.degrees(indie_sim.read_nominal(indie_sim.PARAM_DIR).beam_angles)
    assert ranges.shape[1] == len(angles) == 286
    for target in (0.0, 180.0):
        side = ranges[:, int(np.argmin(np.abs(angles - target)))]
        hits = side[side > 0]
        assert len(hits) > 0.5 * len(side)
        assert 7.0 < np.median(hits) < 25.0
    # range noise is small: facades are flat, so consecutive side returns barely differ
    assert np.median(np.abs(np.diff(hits))) < 0.2
