"""The core's numbers do not depend on which vector unit numpy picks (slam_core.fpmath).

numpy chooses a ufunc's inner loop by the CPU: its AVX-512 float64 exp, log, arctan2 and
arcsin differ from its other paths in the last bit (about 5 % of exp's values), and the
particle filter turns one such bit into another trajectory, so a job resumed on a worker
with another CPU would not give the same bytes. ``NPY_DISABLE_CPU_FEATURES`` makes this
machine take the paths of a smaller CPU; the same script, run with and without, must print
the same digests. Before slam_core.fpmath, the weight, field, covariance, heading and TUM
digests below all differed on an AVX-512 machine (session 12).
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from slam_core import fpmath

# Digests of the core's functions that take exp, log, arctan2 or arcsin, and of a short
# filter run, on fixed inputs.
SCRIPT = """
import hashlib, json, sys
from pathlib import Path
import numpy as np
from slam_core.engine import SlamEngine
from slam_core.config import RunParams
from slam_core.io.dataset import open_dataset
from slam_core.io.tum import read_tum
from slam_core.motion import odometry_of
from slam_core.odometry import drivable_path
from slam_core.particle_filter import log_softmax_update, softmax
from slam_core.pipeline import prepare_inputs
from slam_core.posegraph_match import KeyframeScans, build_grid, field_of, match_covariance
from slam_core.profiles import resolve
from slam_core.trajectory import Trajectory

def digest(*arrays):
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]

rng = np.random.default_rng(7)
out = {}
lw = rng.normal(0.0, 3.0, 2000)
log_softmax_update(lw, rng.normal(0.0, 50.0, 2000), 7.0)
out["weights"] = digest(lw, softmax(rng.normal(0.0, 20.0, 2000)))
volume = rng.normal(0.0, 30.0, (9, 21, 21))
out["covariance"] = digest(match_covariance(volume, np.linspace(-0.05, 0.05, 9), 0.1, 5.0))
ref = np.cumsum(rng.normal(0.0, 1.0, (500, 3)), axis=0)
path = drivable_path(Trajectory(np.arange(500, dtype=np.int64) * 10**8, ref), 50.0)
out["heading"] = digest(path.poses)
q = rng.normal(0.0, 1.0, (300, 4))
q /= np.linalg.norm(q, axis=1, keepdims=True)
rows = [f"{i + 1} {x:.6f} {y:.6f} 0 {a:.9f} {b:.9f} {c:.9f} {d:.9f}"
        for i, ((x, y), (a, b, c, d)) in enumerate(zip(rng.normal(0, 9, (300, 2)), q))]
tum = Path(sys.argv[2]) / "q.tum"
tum.write_text("\\n".join(rows) + "\\n")
out["tum"] = digest(read_tum(tum).poses)
scans = KeyframeScans(np.zeros((1, 3)), [rng.uniform(-8.0, 8.0, (400, 2))], np.zeros(2))
out["field"] = digest(field_of(build_grid(scans, 0.1), 0.2, 4).field)
dataset = open_dataset(Path(sys.argv[1]))
params = RunParams(particles=40, seed=2, frame_every=0, video=False, loop_closure=False)
inputs = prepare_inputs(dataset, params, odometry_of(dataset))
engine = SlamEngine(inputs, resolve(params, inputs)[0])
engine.run()
out["filter"] = digest(engine.state.poses, engine.state.log_weights, engine.state.particles)
print(json.dumps(out))
"""


def _vector_paths() -> list[str]:
    """numpy's dispatch targets above its baseline that this CPU has."""
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    return [t for t in __cpu_dispatch__ if __cpu_features__.get(t)]


# numpy ufuncs measured to take CPU-dependent paths (float64 exp, log, tan, arctan2, arctan,
# arcsin, expm1, log1p, power differ with and without AVX-512), and their relatives.
NUMPY_BY_CPU = re.compile(
    r"np\.(exp|exp2|expm1|log|log2|log10|log1p|logaddexp|power|tan|tanh|sinh|cosh"
    r"|arctan2|arctan|arcsin|arccos|angle)\("
)


def test_the_core_calls_no_numpy_function_whose_bits_depend_on_the_cpu() -> None:
    core = Path(__file__).resolve().parents[1] / "slam_core"
    calls = [
        f"{path.relative_to(core.parent)}:{n}"
        for path in sorted(core.rglob("*.py"))
        for n, line in enumerate(path.read_text().splitlines(), 1)
        if NUMPY_BY_CPU.search(line.split("#")[0])
    ]
    assert not calls, f"use slam_core.fpmath (or math for a scalar) at {calls}"


def test_fpmath_matches_numpy_within_a_bit_and_keeps_its_edge_cases() -> None:
    rng = np.random.default_rng(0)
    x = rng.uniform(-30.0, 5.0, 5000)
    p = rng.uniform(1e-6, 1e6, 5000)
    y = rng.normal(0.0, 1.0, 5000)
    np.testing.assert_allclose(fpmath.exp(x), np.exp(x), rtol=3e-16, atol=0)
    np.testing.assert_allclose(fpmath.log(p), np.log(p), rtol=3e-16, atol=1e-300)
    np.testing.assert_allclose(fpmath.arctan2(y, x), np.arctan2(y, x), rtol=3e-16, atol=1e-300)
    s = rng.uniform(-1.0, 1.0, 5000)
    np.testing.assert_allclose(fpmath.arcsin(s), np.arcsin(s), rtol=3e-16, atol=1e-300)
    assert fpmath.log(0.0) == -math.inf and math.isnan(fpmath.log(-1.0))
    assert math.isnan(fpmath.arcsin(1.5)) and fpmath.arcsin(1.0) == math.pi / 2
    assert fpmath.arctan2(0.0, -1.0) == math.pi and fpmath.arctan2(-1.0, 0.0) == -math.pi / 2
    with np.errstate(over="ignore"):
        assert fpmath.exp(-800.0) == 0.0 and fpmath.exp(800.0) == math.inf
    assert fpmath.exp(np.float64(0.5)) == math.exp(0.5)


@pytest.mark.slow
def test_core_gives_the_same_bits_on_every_vector_path(tmp_path: Path) -> None:
    targets = _vector_paths()
    if not targets:
        pytest.skip("this CPU has no numpy dispatch target above the baseline to turn off")
    from slam_core.synth import generate_drive

    drive = tmp_path / "drive"
    generate_drive(drive, 15.0, seed=3)
    base = {k: v for k, v in os.environ.items() if k != "NPY_DISABLE_CPU_FEATURES"}
    runs = {}
    # The baseline's paths only, then one target more at a time up to all this CPU has.
    for n in range(len(targets) + 1):
        env = (
            {**base, "NPY_DISABLE_CPU_FEATURES": " ".join(targets[n:])}
            if n < len(targets)
            else base
        )
        done = subprocess.run(
            [sys.executable, "-c", SCRIPT, str(drive), str(tmp_path)],
            env=env,
            capture_output=True,
            text=True,
            check=True,
        )
        runs[env.get("NPY_DISABLE_CPU_FEATURES", "native")] = json.loads(done.stdout)
    reference = runs["native"]
    for disabled, digests in runs.items():
        changed = sorted(k for k in reference if digests[k] != reference[k])
        assert not changed, f"with {disabled} off, these differ: {changed}"
