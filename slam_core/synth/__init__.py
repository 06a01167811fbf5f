"""Synthetic driving logs with known ground truth, in the dataset layout of DATASET.md.

``generate_drive(out, duration_s, seed)`` writes a city drive: ray-cast lidar scans with
the real (tilted) mounting, wheel encoder ticks from slightly wrong wheel sizes, a biased
gyro, the parameter files, the true trajectory and a record of the hidden truth.
"""

from slam_core.synth.config import SynthConfig
from slam_core.synth.generate import Scene, build_scene, generate_drive

__all__ = ["Scene", "SynthConfig", "build_scene", "generate_drive"]
