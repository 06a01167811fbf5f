"""Every knob of the drive generator, with the real KAIST car as the default.

Sensor geometry defaults are copied from the real ``param/`` files, so a generated
dataset's ``param/`` folder is byte-identical to the real one unless a knob is changed.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal, get_args

import numpy as np

from slam_core.calibration import (
    Calibration,
    CameraModel,
    EncoderParams,
    Extrinsic,
    LidarParams,
)
from slam_core.errors import ParameterError

Vec3 = tuple[float, float, float]
Mat3 = tuple[float, float, float, float, float, float, float, float, float]

# Real car (param/Vehicle2*.txt). The RPY lines are kept as written in the files.
KAIST_LIDAR_ROTATION: Mat3 = (
    0.00130201, 0.796097, 0.605167,
    0.999999, -0.000419027, -0.00160026,
    -0.00102038, 0.605169, -0.796097,
)  # fmt: skip
KAIST_LIDAR_TRANSLATION: Vec3 = (0.8349, -0.0126869, 1.76416)
KAIST_LIDAR_RPY: Vec3 = (142.759, 0.0584636, 89.9254)
KAIST_FOG_TRANSLATION: Vec3 = (-0.335, -0.035, 0.78)
KAIST_STEREO_ROTATION: Mat3 = (
    -0.00680499, -0.0153215, 0.99985,
    -0.999977, 0.000334627, -0.00680066,
    -0.000230383, -0.999883, -0.0153234,
)  # fmt: skip
KAIST_STEREO_TRANSLATION: Vec3 = (1.64239, 0.247401, 1.58411)
KAIST_STEREO_RPY: Vec3 = (-90.878, 0.0132, -90.3899)
IDENTITY: Mat3 = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)

# World styles (slam_core.synth.worlds): 'city' is the original generator's world.
World = Literal["city", "grid", "suburb", "mixed", "lookalike"]
WORLDS: tuple[str, ...] = get_args(World)
SPEED_LIMIT_MPS = 30.0  # top speed the generator accepts (the route is a city's streets)
# Ratios of the smallest to the largest drawn error that the defaults use, kept when
# only the largest is given (with_wheel_error, with_gyro_bias_deg_h).
WHEEL_ERROR_MIN_RATIO = 0.4
GYRO_BIAS_MIN_RATIO = 0.5


def kaist_cameras() -> tuple[CameraModel, CameraModel]:
    """The real left and right camera calibration (param/left_camera.yaml, right_camera.yaml)."""
    left = CameraModel(
        width=1280,
        height=560,
        camera_matrix=np.array(
            [
                [8.1690378992770002e02, 5.0510166700000003e-01, 6.0850726281690004e02],
                [0.0, 8.1156803828490001e02, 2.6347599764440002e02],
                [0.0, 0.0, 1.0],
            ]
        ),
        distortion=np.array(
            [
                -5.6143027800000002e-02,
                1.3952563200000001e-01,
                -1.2155906999999999e-03,
                -9.7281389999999998e-04,
                -8.0878168799999997e-02,
            ]
        ),
        rectification=np.array(
            [
                [9.9996942080938533e-01, 3.6208456669806118e-04, -7.8119357978017733e-03],
                [-3.4412461339106772e-04, 9.9999729518344416e-01, 2.3002617343453663e-03],
                [7.8127475572218850e-03, -2.2975031148170580e-03, 9.9996684067775188e-01],
            ]
        ),
        projection=np.array(
            [
                [7.7537235550066748e02, 0.0, 6.1947309112548828e02, 0.0],
                [0.0, 7.7537235550066748e02, 2.5718049049377441e02, 0.0],
                [0.0, 0.0, 1.0, 0.0],
            ]
        ),
        name="/stereo/left",
    )
    right = CameraModel(
        width=1280,
        height=560,
        camera_matrix=np.array(
            [
                [8.1378205539589999e02, 3.4880336220000002e-01, 6.1386419539320002e02],
                [0.0, 8.0852165574269998e02, 2.4941049348650000e02],
                [0.0, 0.0, 1.0],
            ]
        ),
        distortion=np.array(
            [
                -5.4921981799999998e-02,
                1.4243657430000001e-01,
                7.5412299999999996e-05,
                -6.7560530000000001e-04,
                -8.5665408299999996e-02,
            ]
        ),
        rectification=np.array(
            [
                [9.9998812489422739e-01, 2.4089155522231892e-03, -4.2364131513853301e-03],
                [-2.4186483057924992e-03, 9.9999444433315865e-01, -2.2937835970734117e-03],
                [4.2308640843048539e-03, 2.3040027516418276e-03, 9.9998839561287933e-01],
            ]
        ),
        projection=np.array(
            [
                [7.7537235550066748e02, 0.0, 6.1947309112548828e02, -3.6841758740842312e02],
                [0.0, 7.7537235550066748e02, 2.5718049049377441e02, 0.0],
                [0.0, 0.0, 1.0, 0.0],
            ]
        ),
        name="/stereo/right",
    )
    return left, right


def rotation_from_rpy_deg(rpy_deg: Vec3) -> np.ndarray:
    """(3, 3) rotation R = Rz(yaw) Ry(pitch) Rx(roll), the files' "XYZ extrinsic" convention."""
    r, p, y = np.deg2rad(rpy_deg)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


@dataclass(frozen=True)
class SynthConfig:
    """Settings of a generated drive. Units are in the names; angles of sensor layouts in deg.

    Noise and calibration errors are drawn from the seed within the given ranges; use
    :meth:`noiseless` for a copy with every noise source and every calibration error off.
    """

    # --- clock: UNIX ns of the first stamp, sensor rates, stamp jitter (fraction of period)
    start_ns: int = 1_544_582_648_000_000_000
    start_offset_max_ns: int = 500_000_000
    lidar_hz: float = 100.0
    encoder_hz: float = 100.0
    fog_hz: float = 1000.0
    stamp_jitter: float = 0.02

    # --- world style (see slam_core.synth.worlds); the block, lot, building and clutter
    # fields below are the 'city' world's, the other styles carry their own
    world: World = "city"
    # --- city: a grid of blocks between street centre lines, built up by box buildings
    blocks_x: int = 5
    blocks_y: int = 4
    block_min_m: float = 70.0
    block_max_m: float = 140.0
    street_width_min_m: float = 12.0
    street_width_max_m: float = 20.0
    sidewalk_m: float = 3.0
    lot_min_m: float = 12.0
    lot_max_m: float = 40.0
    setback_max_m: float = 3.0
    building_height_min_m: float = 6.0
    building_height_max_m: float = 60.0
    empty_lot_prob: float = 0.12
    outer_band_m: float = 45.0
    parked_cars_per_100m: float = 3.0
    pole_spacing_m: float = 30.0

    # --- route and speed profile
    lane_offset_m: float = 2.0
    corner_radius_m: float = 10.0
    straight_prob: float = 0.45
    speed_min_mps: float = 7.0
    speed_max_mps: float = 12.0
    lateral_accel_mps2: float = 2.0
    accel_mps2: float = 1.2
    decel_mps2: float = 2.0
    initial_speed_mps: float = 4.6
    stop_prob: float = 0.1
    stop_min_s: float = 4.0
    stop_max_s: float = 20.0
    first_stop: bool = True

    # --- lidar layout (lidar_param.txt) and mounting (Vehicle2Lidar.txt)
    n_beams: int = 286
    lidar_fov_deg: float = 190.0
    lidar_start_deg: float = -5.0
    lidar_end_deg: float = 185.0
    lidar_resolution_deg: float | None = 0.666
    lidar_max_range_m: float = 80.0
    lidar_rotation: Mat3 = KAIST_LIDAR_ROTATION
    lidar_translation: Vec3 = KAIST_LIDAR_TRANSLATION
    lidar_rpy_deg: Vec3 | None = KAIST_LIDAR_RPY
    lidar_name: str = "LMS511"
    range_noise_m: float = 0.02
    dropout_prob: float = 0.003

    # --- wheel encoders (EncoderParameter.txt holds the nominal values)
    encoder_resolution: int = 4096
    left_diameter_m: float = 0.623479
    right_diameter_m: float = 0.622806
    wheel_base_m: float = 1.52439
    # True diameter = nominal * (1 + e), |e| uniform in this range with a random sign.
    diameter_error_min: float = 0.002
    diameter_error_max: float = 0.005
    # Relative noise on each encoder interval's wheel distance (slip, tyre deformation).
    wheel_slip_sigma: float = 0.003
    random_initial_counts: bool = True

    # --- fibre-optic gyro (Vehicle2FOG.txt)
    fog_rotation: Mat3 = IDENTITY
    fog_translation: Vec3 = KAIST_FOG_TRANSLATION
    fog_rpy_deg: Vec3 | None = (0.0, 0.0, 0.0)
    # Yaw-rate bias |b| uniform in this range (rad/s), random sign.
    gyro_bias_min_rad_s: float = 1.5e-4
    gyro_bias_max_rad_s: float = 3.0e-4
    gyro_noise_rad: float = 2e-6
    gyro_tilt_noise_rad: float = 2e-6

    # --- stereo rig (Vehicle2Stereo.txt, stereo_param.txt, camera YAMLs)
    stereo_rotation: Mat3 = KAIST_STEREO_ROTATION
    stereo_translation: Vec3 = KAIST_STEREO_TRANSLATION
    stereo_rpy_deg: Vec3 | None = KAIST_STEREO_RPY
    stereo_baseline_mm: float = 475.143600050775
    # --- stereo images (stereo_images/, ground_truth_texture.*): rendered when on
    stereo_images: bool = False
    stereo_hz: float = 1.0
    stereo_max_distance_m: float = 300.0  # farther surfaces show as haze (sky colour)
    stereo_pixel_noise: float = 1.5  # std of per-pixel sensor noise, 8-bit levels
    stereo_truth_resolution_m: float = 0.1  # cell of ground_truth_texture.npy
    stereo_truth_band_m: float = 25.0  # truth cells within this distance of the path

    # Over 80 lines: one check per field, each with its own message (a flat list reads
    # better than grouping the checks into helpers).
    def __post_init__(self) -> None:
        def need(ok: bool, message: str) -> None:
            if not ok:
                raise ParameterError(f"SynthConfig: {message}")

        for name in ("lidar_hz", "encoder_hz", "fog_hz", "stereo_hz"):
            need(bool(np.isfinite(getattr(self, name))) and getattr(self, name) > 0,
                 f"{name} must be a positive number of Hz, got {getattr(self, name)}")  # fmt: skip
        need(self.lidar_hz <= 1000.0, f"lidar_hz must be <= 1000, got {self.lidar_hz}")
        need(0 <= self.stamp_jitter < 0.5, "stamp_jitter must be in [0, 0.5)")
        need(self.blocks_x >= 1 and self.blocks_y >= 1, "need at least one block each way")
        need(
            0 < self.block_min_m <= self.block_max_m,
            "block_min_m must be positive and <= block_max_m",
        )
        need(
            0 < self.street_width_min_m <= self.street_width_max_m,
            "street widths must be positive and ordered",
        )
        need(
            self.block_min_m > self.street_width_max_m + 2 * self.corner_radius_m + 10,
            "blocks too short for the streets and corner radius",
        )
        need(0 < self.lot_min_m <= self.lot_max_m, "lot sizes must be positive and ordered")
        need(
            0 < self.building_height_min_m <= self.building_height_max_m,
            "building heights must be positive and ordered",
        )
        need(0 <= self.empty_lot_prob < 1, "empty_lot_prob must be in [0, 1)")
        need(0 <= self.lane_offset_m < self.street_width_min_m / 2 - 2.0, "lane_offset_m too big")
        need(self.corner_radius_m > self.lane_offset_m + 1.0, "corner radius too small")
        need(self.world in WORLDS, f"world must be one of {', '.join(WORLDS)}, got {self.world!r}")
        need(
            0 < self.speed_min_mps <= self.speed_max_mps,
            f"speeds must be positive and ordered (speed_min_mps {self.speed_min_mps} > "
            f"speed_max_mps {self.speed_max_mps}?)",
        )
        need(
            self.speed_max_mps <= SPEED_LIMIT_MPS,
            f"speed_max_mps must be <= {SPEED_LIMIT_MPS:g} m/s, got {self.speed_max_mps}",
        )
        for name in ("lateral_accel_mps2", "accel_mps2", "decel_mps2"):
            need(getattr(self, name) > 0, f"{name} must be positive")
        need(self.initial_speed_mps >= 0, "initial_speed_mps must be >= 0")
        need(0 <= self.stop_prob <= 1, "stop_prob must be in [0, 1]")
        need(0 < self.stop_min_s <= self.stop_max_s, "stop durations must be positive, ordered")
        need(self.n_beams >= 2, "n_beams must be >= 2")
        need(self.lidar_end_deg > self.lidar_start_deg, "lidar end angle must exceed start")
        need(self.lidar_max_range_m > 0, "lidar_max_range_m must be positive")
        need(self.range_noise_m >= 0 and 0 <= self.dropout_prob < 1, "bad lidar noise settings")
        need(self.encoder_resolution > 0, "encoder_resolution must be positive")
        need(
            min(self.left_diameter_m, self.right_diameter_m, self.wheel_base_m) > 0,
            "wheel diameters and base must be positive",
        )
        need(
            0 <= self.diameter_error_min <= self.diameter_error_max < 0.2,
            "diameter errors must be ordered, in [0, 0.2)",
        )
        need(
            0 <= self.gyro_bias_min_rad_s <= self.gyro_bias_max_rad_s,
            "gyro bias range must be ordered and >= 0",
        )
        need(
            min(self.wheel_slip_sigma, self.gyro_noise_rad, self.gyro_tilt_noise_rad) >= 0,
            "noise levels must be >= 0",
        )
        need(self.stereo_baseline_mm > 0, "stereo_baseline_mm must be positive")
        need(self.stereo_max_distance_m > 1.0, "stereo_max_distance_m must exceed 1 m")
        need(0 <= self.stereo_pixel_noise <= 50, "stereo_pixel_noise must be in [0, 50]")
        need(
            0 < self.stereo_truth_resolution_m <= 5.0 and self.stereo_truth_band_m > 0,
            "stereo truth resolution must be in (0, 5] m and its band positive",
        )
        if self.stereo_images:
            # The right camera's projection matrix states the baseline too (P[0, 3] = -f b;
            # the real files agree to 6 um): images rendered from another baseline would
            # contradict the YAML files.
            right = kaist_cameras()[1].projection
            need(
                abs(-right[0, 3] / right[0, 0] - self.stereo_baseline_mm / 1000.0) < 1e-4,
                "stereo_images needs stereo_baseline_mm to match right_camera.yaml's P",
            )
        for name in ("lidar", "fog", "stereo"):
            rotation = np.array(getattr(self, f"{name}_rotation"), dtype=np.float64)
            need(rotation.shape == (9,), f"{name}_rotation needs 9 numbers (row-major)")
            rotation = rotation.reshape(3, 3)
            need(
                np.abs(rotation @ rotation.T - np.eye(3)).max() < 1e-4
                and np.linalg.det(rotation) > 0,
                f"{name}_rotation is not a rotation matrix",
            )
            rpy = getattr(self, f"{name}_rpy_deg")
            if rpy is not None:
                need(
                    np.abs(rotation_from_rpy_deg(rpy) - rotation).max() < 1e-3,
                    f"{name}_rpy_deg does not match {name}_rotation (set it to None)",
                )

    # --- derived views ------------------------------------------------------------
    def noiseless(self) -> SynthConfig:
        """A copy with every noise source and calibration error off (true = file values)."""
        return dataclasses.replace(
            self,
            range_noise_m=0.0,
            dropout_prob=0.0,
            diameter_error_min=0.0,
            diameter_error_max=0.0,
            wheel_slip_sigma=0.0,
            gyro_bias_min_rad_s=0.0,
            gyro_bias_max_rad_s=0.0,
            gyro_noise_rad=0.0,
            gyro_tilt_noise_rad=0.0,
            stereo_pixel_noise=0.0,
        )

    def with_level_lidar(
        self,
        n_beams: int = 180,
        start_deg: float = -90.0,
        end_deg: float = 90.0,
        height_m: float = 1.0,
    ) -> SynthConfig:
        """A copy with a level lidar (lidar axes = vehicle axes) at ``height_m`` on the roof."""
        return dataclasses.replace(
            self,
            n_beams=n_beams,
            lidar_fov_deg=end_deg - start_deg,
            lidar_start_deg=start_deg,
            lidar_end_deg=end_deg,
            lidar_resolution_deg=None,
            lidar_rotation=IDENTITY,
            lidar_translation=(0.0, 0.0, height_m),
            lidar_rpy_deg=(0.0, 0.0, 0.0),
        )

    def with_wheel_error(self, largest: float) -> SynthConfig:
        """A copy whose wheel-diameter errors |e| are drawn in [0.4, 1] x ``largest``
        (a fraction, e.g. 0.01 for 1 %; the defaults' 0.002..0.005 keep that ratio)."""
        if not (np.isfinite(largest) and 0 <= largest < 0.2):
            raise ParameterError(f"wheel error must be a fraction in [0, 0.2), got {largest}")
        return dataclasses.replace(
            self, diameter_error_min=WHEEL_ERROR_MIN_RATIO * largest, diameter_error_max=largest
        )

    def with_gyro_bias_deg_h(self, largest: float) -> SynthConfig:
        """A copy whose gyro yaw-rate bias |b| is drawn in [0.5, 1] x ``largest`` deg/h
        (the defaults' 1.5e-4..3e-4 rad/s, 31..62 deg/h, keep that ratio)."""
        if not (np.isfinite(largest) and 0 <= largest <= 3600):
            raise ParameterError(f"gyro bias must be in [0, 3600] deg/h, got {largest}")
        rad_s = float(np.deg2rad(largest) / 3600.0)
        return dataclasses.replace(
            self, gyro_bias_min_rad_s=GYRO_BIAS_MIN_RATIO * rad_s, gyro_bias_max_rad_s=rad_s
        )

    @property
    def beam_step_deg(self) -> float:
        """Angular resolution written to lidar_param.txt (the real file rounds 190/285)."""
        if self.lidar_resolution_deg is not None:
            return self.lidar_resolution_deg
        return (self.lidar_end_deg - self.lidar_start_deg) / (self.n_beams - 1)

    def nominal_calibration(self) -> Calibration:
        """The calibration the ``param/`` files state (nominal wheel sizes, not the true ones)."""
        left, right = kaist_cameras()

        def extrinsic(rotation: Mat3, translation: Vec3) -> Extrinsic:
            return Extrinsic(
                np.array(rotation, dtype=np.float64).reshape(3, 3),
                np.array(translation, dtype=np.float64),
            )

        return Calibration(
            encoder=EncoderParams(
                resolution=float(self.encoder_resolution),
                left_diameter=self.left_diameter_m,
                right_diameter=self.right_diameter_m,
                wheel_base=self.wheel_base_m,
            ),
            lidar=LidarParams(
                fov_deg=self.lidar_fov_deg,
                start_angle_deg=self.lidar_start_deg,
                end_angle_deg=self.lidar_end_deg,
                angular_resolution_deg=self.beam_step_deg,
                max_range=self.lidar_max_range_m,
            ),
            vehicle_to_lidar=extrinsic(self.lidar_rotation, self.lidar_translation),
            vehicle_to_fog=extrinsic(self.fog_rotation, self.fog_translation),
            vehicle_to_stereo=extrinsic(self.stereo_rotation, self.stereo_translation),
            stereo_baseline_m=self.stereo_baseline_mm / 1000.0,
            left_camera=left,
            right_camera=right,
        )

    def to_json(self) -> dict[str, Any]:
        """Plain JSON-able dict of every field (the image-rendering fields only when
        ``stereo_images`` is on, so a drive without images records what it always did;
        ``world`` only when it is not 'city', so a city drive's record is as before)."""
        skip = set() if self.stereo_images else set(STEREO_RENDER_FIELDS)
        if self.world == "city":
            skip.add("world")
        return {
            f.name: _jsonable(getattr(self, f.name))
            for f in dataclasses.fields(self)
            if f.name not in skip
        }


# Fields that only matter when stereo images are rendered (see SynthConfig.to_json).
STEREO_RENDER_FIELDS = frozenset(
    {
        "stereo_max_distance_m",
        "stereo_pixel_noise",
        "stereo_truth_resolution_m",
        "stereo_truth_band_m",
    }
)


def _jsonable(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_jsonable(v) for v in value]
    return value
