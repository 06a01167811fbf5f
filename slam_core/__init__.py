"""Particle-filter SLAM on driving logs: the numerical core.

Pure maths lives in the top-level modules (motion, lidar, geometry, grid, filter);
file reading and writing in ``slam_core.io``; the drive generator in ``slam_core.synth``;
the command line in ``slam_core.cli``.
"""

# The one version string: the package (pyproject reads it), `slam --version`, the OpenAPI
# document and /healthz.
__version__ = "0.2.0"
