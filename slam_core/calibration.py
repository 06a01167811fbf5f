"""Calibration of the car's sensors, as read from the dataset's ``param/`` folder.

Plain frozen dataclasses over numpy arrays; parsing lives in ``slam_core.io.paramfiles``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Extrinsic:
    """Pose of a sensor in the vehicle frame: ``p_vehicle = R @ p_sensor + T``.

    ``rotation`` is (3, 3), ``translation`` (3,) in metres. Vehicle frame: x forward,
    y left, z up.
    """

    rotation: np.ndarray
    translation: np.ndarray

    @staticmethod
    def identity() -> Extrinsic:
        return Extrinsic(np.eye(3), np.zeros(3))

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) sensor-frame points to (..., 3) vehicle-frame points."""
        return points @ self.rotation.T + self.translation


@dataclass(frozen=True)
class EncoderParams:
    """Wheel encoders: ticks per revolution, wheel diameters and base in metres."""

    resolution: float
    left_diameter: float
    right_diameter: float
    wheel_base: float

    @property
    def metres_per_tick(self) -> tuple[float, float]:
        """Distance per tick of the left and right wheel (pi * D / resolution)."""
        return (
            float(np.pi * self.left_diameter / self.resolution),
            float(np.pi * self.right_diameter / self.resolution),
        )


@dataclass(frozen=True)
class LidarParams:
    """2D lidar beam layout in degrees (lidar frame, from x towards y) and max range in m."""

    fov_deg: float
    start_angle_deg: float
    end_angle_deg: float
    angular_resolution_deg: float
    max_range: float

    def beam_angles(self, n_beams: int) -> np.ndarray:
        """(n_beams,) beam angles in radians: start + i * (end - start) / (B - 1)."""
        if n_beams == 1:
            return np.array([np.deg2rad(self.start_angle_deg)])
        return np.deg2rad(
            self.start_angle_deg
            + np.arange(n_beams) * (self.end_angle_deg - self.start_angle_deg) / (n_beams - 1)
        )


@dataclass(frozen=True)
class CameraModel:
    """One camera of an OpenCV calibration file (matrices as float64 arrays)."""

    width: int
    height: int
    camera_matrix: np.ndarray  # (3, 3)
    distortion: np.ndarray  # (k,)
    rectification: np.ndarray  # (3, 3)
    projection: np.ndarray  # (3, 4)
    name: str = ""
    distortion_model: str = "plumb_bob"


@dataclass(frozen=True)
class Calibration:
    """Everything ``param/`` holds. Cameras are optional: no texture map without them."""

    encoder: EncoderParams
    lidar: LidarParams
    vehicle_to_lidar: Extrinsic
    vehicle_to_fog: Extrinsic
    vehicle_to_stereo: Extrinsic | None = None
    stereo_baseline_m: float | None = None
    left_camera: CameraModel | None = None
    right_camera: CameraModel | None = None
    notes: dict[str, str] = field(default_factory=dict)
