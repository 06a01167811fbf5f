"""The one validated parameter model of a SLAM run (``RunParams``).

The CLI builds it from its flags, the HTTP service accepts exactly this model as a request
body, and the engine reads nothing else. Every field has bounds and a message a user can
act on; unknown fields are refused (a misspelt option must not be silently ignored).
"""

from __future__ import annotations

import math
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from slam_core.errors import ParameterError
from slam_core.particle_filter import ResamplingMethod
from slam_core.texture import TextureParams

LOG4 = math.log(4.0)


class RunParams(BaseModel):
    """Everything a SLAM run takes. Distances in metres, angles in radians unless named ``_deg``.

    Defaults are the best-measured configuration on generated drives (speed, accuracy and
    the variants tried are in ``bench/RESULTS.md``); the paper's own settings are noted
    per field.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)

    # --- profile: the settings chosen from the data (slam_core.profiles) -----------------
    profile: Literal["auto", "car", "indoor"] = Field(
        "auto",
        description=(
            "Settings for the kind of log: 'car' (these defaults; with a gyro that holds its "
            "heading standing still, at most 30 deg/h (a drive without stops: gyro noise "
            "at most 0.25 deg/sqrt(h)), also free_stop 0.4, "
            "noise_xy_per_sqrt_m 0.0212 instead of noise_xy_frac, heading_sigma_deg 0.2, "
            "loop_closure on) or "
            "'indoor' (a laser log at walking speed: 5 cm cells, every scan, wide yaw "
            "search, likelihood field, loop closure); 'auto' picks from the log's speed and "
            "beam geometry. Options given explicitly always win over the profile."
        ),
    )

    # --- filter size, input selection, reproducibility ---------------------------------
    particles: int = Field(100, ge=1, le=100_000, description="Number of particles (paper: 50).")
    scan_stride: int = Field(1, ge=1, le=10_000, description="Use every n-th lidar scan.")
    seed: int = Field(0, ge=0, le=2**63 - 1, description="Seed of the run's random generator.")
    max_scans: int | None = Field(
        None, ge=1, description="Stop after this many processed scans (None: all)."
    )

    # --- lidar point selection --------------------------------------------------------
    min_range: float = Field(2.0, ge=0.0, description="Closer returns are dropped (paper: 2 m).")
    max_range: float = Field(75.0, gt=0.0, description="Farther returns are dropped (paper: 75 m).")
    z_min: float | None = Field(
        None, description="Keep points at or above this height in the vehicle frame (m)."
    )
    z_max: float | None = Field(
        None, description="Keep points at or below this height in the vehicle frame (m)."
    )
    min_points: int = Field(
        50, ge=1, description="Scans with fewer valid points skip the update and the mapping."
    )

    # --- occupancy grid -----------------------------------------------------------------
    resolution: float = Field(0.2, gt=0.0, le=10.0, description="Cell size (m); paper: 1 m.")
    tile_size: int = Field(64, ge=8, le=1024, description="Cells per tile side (power of 2).")
    log_odds_hit: float = Field(LOG4, gt=0.0, description="Added to the cell a beam ends in.")
    log_odds_free: float = Field(LOG4, gt=0.0, description="Subtracted from cells a beam crosses.")
    log_odds_clamp: float = Field(100.0, gt=0.0, description="Log-odds are clamped to +-this.")
    free_stop: float = Field(
        0.0,
        ge=0.0,
        le=10.0,
        description="Incidence-aware misses (m, 0: off): a beam clears cells only until it "
        "comes within this distance of the surface it ends on (the surface direction from "
        "the neighbouring returns), so beams grazing a wall do not erase it.",
    )

    # --- observation model: map correlation -------------------------------------------
    offsets_k: int = Field(
        4, ge=0, le=20, description="xy offsets searched: (2k+1)^2 cells (paper: k=4, 9x9)."
    )
    yaw_offsets: int = Field(
        1, ge=0, le=20, description="Yaw offsets searched each side of 0 (0: no yaw search)."
    )
    yaw_step_deg: float = Field(0.1, gt=0.0, le=10.0, description="Spacing of yaw offsets (deg).")
    correlation: Literal["occupied", "known", "field"] = Field(
        "known",
        description=(
            "'occupied': number of scan points on occupied cells (paper); 'known': the same, "
            "counting only the points that fall on known cells from the current estimate, "
            "the same points for every particle and offset, so points beyond the edge of the "
            "map do not reward pulling the scan back onto the part already seen; 'field': "
            "the known points scored on a likelihood field, exp(-d^2 / (2 field_sigma^2)) "
            "of the distance d to the nearest occupied cell, interpolated, every xy offset "
            "at every yaw offset, the best refined below a cell."
        ),
    )
    field_sigma: float = Field(
        0.3, gt=0.0, le=10.0, description="Width (m) of the likelihood field ('field')."
    )
    search: Literal["multires", "exhaustive"] = Field(
        "multires",
        description=(
            "How the count models ('occupied', 'known') find each particle's best offset: "
            "'multires' skips offsets whose bound (a 3 x 3 max-dilated map and the prior) "
            "cannot beat the best so far, the same answer bit for bit with a fraction of "
            "the lookups (slam_core.search); 'exhaustive' counts every offset "
            "(slam_core.kernels.correlate). 'field' always scores every offset."
        ),
    )
    offset_sigma: float | None = Field(
        0.05,
        gt=0.0,
        description=(
            "Gaussian prior (m) on the xy offset, in correlation units per point; keeps a "
            "flat correlation (long street) at the predicted pose. None: no prior (paper)."
        ),
    )
    yaw_sigma_deg: float | None = Field(
        0.1,
        gt=0.0,
        description="Gaussian prior (deg) on the yaw offset, in correlation units (points); "
        "None: no prior.",
    )
    heading_sigma_deg: float | None = Field(
        None,
        gt=0.0,
        description=(
            "Gyro heading prior (deg), in correlation units (points): each particle's "
            "heading after a yaw offset is penalised by its offset from the odometry "
            "heading plus a reference correction that follows the estimate only slowly "
            "(over heading_distance metres), so the map cannot turn the estimate faster "
            "than the gyro drifts. None: off (default; 0.2 with heading_distance 25 meets "
            "the 10-minute target but fails the large-gyro-bias tests, bench/RESULTS.md)."
        ),
    )
    heading_distance: float = Field(
        25.0,
        gt=0.0,
        description="Distance (m) over which the heading prior's reference correction "
        "relaxes towards the estimate (leaky average).",
    )
    move_to_best: bool = Field(
        True, description="Move each particle to its best offset (course method)."
    )
    temperature: float = Field(
        6.0, gt=0.0, description="Softmax temperature: weight ~ exp(correlation / temperature)."
    )
    neff_threshold: float = Field(
        0.2, gt=0.0, le=1.0, description="Resample when N_eff < this fraction of N (paper: 0.2)."
    )
    resampling: ResamplingMethod = "stratified"
    map_update_from: Literal["best", "mean"] = Field(
        "mean", description="Pose the map and trajectory follow: best particle (paper) or mean."
    )

    # --- motion noise: sigma = frac * |increment| + floor, per scan ---------------------
    noise_xy_frac: float = Field(
        0.1, ge=0.0, description="xy noise std per metre of motion (paper: v/10)."
    )
    noise_xy_per_sqrt_m: float = Field(
        0.0,
        ge=0.0,
        description="xy noise std (m) per square root of the metres of a step: a random "
        "walk whose spread per metre is the same at any scan rate.",
    )
    noise_yaw_frac: float = Field(
        0.1, ge=0.0, description="Yaw noise std per radian of turn (paper: omega/10)."
    )
    noise_yaw_per_m: float = Field(
        0.0005, ge=0.0, description="Extra yaw noise std (rad) per metre driven."
    )
    noise_xy_floor: float = Field(0.0, ge=0.0, description="xy noise std (m) added every scan.")
    noise_yaw_floor: float = Field(0.0, ge=0.0, description="Yaw noise std (rad) every scan.")
    scale_distance: float | None = Field(
        None,
        gt=0.0,
        description=(
            "Online odometry scale (m): the translation of every odometry step is multiplied "
            "by a scale estimated from the filter's own motion, a leaky average over this "
            "many metres of the estimate's displacement along the direction of travel over "
            "the odometry's between two updates (bounded to 0.95-1.05), so a wheel-size "
            "error corrected where the scan fixes the along-street position is carried "
            "along streets where it does not. None: off (default)."
        ),
    )

    # --- bad input ----------------------------------------------------------------------
    update_distance: float = Field(
        0.5,
        ge=0.0,
        description="Correlation update and mapping once the car has moved this far (m) "
        "since the last one (0: every scan); every scan is still predicted and output.",
    )
    update_yaw: float = Field(
        0.05, ge=0.0, description="... or turned this much (rad) since the last update."
    )
    max_speed: float = Field(
        60.0, gt=0.0, description="Odometry faster than this (m/s) is an encoder jump."
    )
    max_yaw_rate: float = Field(
        6.0, gt=0.0, description="Odometry turning faster than this (rad/s) is a jump."
    )

    # --- back end: loop closure ------------------------------------------------------
    loop_closure: bool = Field(
        False,
        description=(
            "After the filter, correct the trajectory with the pose-graph back end "
            "(slam_core.posegraph_loops: keyframes, loop candidates from the pose "
            "uncertainty, correlative matching against submaps, verification by score, "
            "ambiguity, a Mahalanobis gate and pairwise consistency, a robust SE(2) graph "
            "solved by GTSAM) and rebuild the map from it. With the heading prior on (a "
            "good gyro) the graph chains the odometry calibrated to the filter (distance "
            "scale, gyro bias). Any length of drive: above 20000 keyframes they are "
            "thinned (summary.json: filter.loop_closure)."
        ),
    )
    loop_closure_keyframe: float = Field(
        0.0,
        ge=0.0,
        description="Back-end keyframe every this many metres of motion (0: 5 cells, "
        "i.e. 1 m at 0.2 m cells; also every 10 deg of turn and 5 s of motion).",
    )

    # --- products: frames, video, texture -------------------------------------------
    frame_every: int = Field(
        500, ge=0, description="A frame (map, path, particles) every this many scans; 0: none."
    )
    frame_max_side: int = Field(1024, ge=64, le=8192, description="Largest frame side (pixels).")
    video: bool = Field(True, description="Make slam.mp4 (H.264) and preview.webp from frames.")
    video_fps: float = Field(20.0, gt=0.0, le=120.0, description="Frames per second of the video.")
    rerun: bool = Field(
        False,
        description="Also write run.rrd, a Rerun recording (map, paths, scans, images); "
        "needs the optional extra slam-service[rerun].",
    )
    texture: TextureParams = Field(
        default_factory=TextureParams, description="Texture map from the stereo images."
    )

    @model_validator(mode="after")
    def _check_consistency(self) -> RunParams:
        if self.max_range <= self.min_range:
            raise ValueError(
                f"max_range ({self.max_range}) must be greater than min_range ({self.min_range})"
            )
        if self.z_min is not None and self.z_max is not None and self.z_max <= self.z_min:
            raise ValueError(f"z_max ({self.z_max}) must be greater than z_min ({self.z_min})")
        if self.tile_size & (self.tile_size - 1):
            raise ValueError(f"tile_size must be a power of 2, got {self.tile_size}")
        if self.resolution < 0.02:
            raise ValueError(f"resolution must be at least 0.02 m, got {self.resolution}")
        return self

    def processed_scans(self, scans: int) -> int:
        """How many of a dataset's ``scans`` a run processes (``scan_stride``, ``max_scans``)."""
        n = -(-scans // self.scan_stride)
        return n if self.max_scans is None else min(n, self.max_scans)

    @property
    def tile_shift(self) -> int:
        """log2 of ``tile_size``."""
        return int(self.tile_size).bit_length() - 1

    @classmethod
    def parse(cls, data: dict[str, Any]) -> RunParams:
        """Validate ``data`` and raise ``ParameterError`` (one line per problem) on failure."""
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            lines = []
            for err in exc.errors():
                loc = ".".join(str(p) for p in err["loc"]) or "params"
                lines.append(f"{loc}: {err['msg']}")
            raise ParameterError("invalid run parameters: " + "; ".join(lines)) from exc
