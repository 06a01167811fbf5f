#!/usr/bin/env bash
# The main job on a built-in default: generate a 300 s urban drive with ground truth, run
# particle-filter SLAM on it, and leave the maps and trajectories in OUT (default ./demo-out).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-demo-out}
bash scripts/setup.sh
.venv/bin/slam synth "$OUT/drive" --duration 300 --seed 3
.venv/bin/slam run "$OUT/drive" --out "$OUT/run"
.venv/bin/slam eval "$OUT/run/trajectory.tum" "$OUT/drive/ground_truth.tum"
echo "artefacts: $OUT/run (occupancy.png, trajectory.tum, summary.json)"
