"""The drive options shared by ``slam synth`` and ``python -m slam_core.synth``: world
style, lidar rate, speeds, wheel and gyro errors, each checked with a message naming
the option."""

from __future__ import annotations

import argparse
import dataclasses
import math

from slam_core.errors import ParameterError
from slam_core.synth.config import SPEED_LIMIT_MPS, WORLDS, SynthConfig

LIDAR_HZ_MAX = 1000.0
WHEEL_ERROR_MAX = 0.1
GYRO_BIAS_MAX_DEG_H = 1000.0


def add_drive_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--world``, ``--lidar-hz``, ``--speed-max``, ``--speed-min``,
    ``--wheel-error`` and ``--gyro-bias-deg-h`` (all default to SynthConfig's)."""
    d = SynthConfig()
    parser.add_argument(
        "--world", choices=WORLDS, default=d.world,
        help="world style: city (irregular blocks), grid (long uniform facades), suburb "
        "(sparse houses, trees, one-sided streets), mixed (districts of the three), "
        f"lookalike (identical blocks) (default {d.world})",
    )  # fmt: skip
    parser.add_argument(
        "--lidar-hz", type=float, metavar="HZ", help=f"lidar scan rate (default {d.lidar_hz:g})"
    )
    parser.add_argument(
        "--speed-max", type=float, metavar="M_S",
        help=f"top cruise speed in m/s, at most {SPEED_LIMIT_MPS:g} (default {d.speed_max_mps:g})",
    )  # fmt: skip
    parser.add_argument(
        "--speed-min", type=float, metavar="M_S",
        help=f"lowest cruise speed in m/s (default {d.speed_min_mps:g})",
    )  # fmt: skip
    parser.add_argument(
        "--wheel-error", type=float, metavar="FRACTION",
        help="largest wheel-diameter error as a fraction (0.01 = 1 %%); each wheel's true "
        "diameter is off by 0.4..1 times this, either sign "
        f"(default {d.diameter_error_max:g})",
    )  # fmt: skip
    parser.add_argument(
        "--gyro-bias-deg-h", type=float, metavar="DEG_H",
        help="largest gyro yaw-rate bias in deg/h; the drive's is 0.5..1 times this, either "
        f"sign (default {math.degrees(d.gyro_bias_max_rad_s) * 3600:.1f})",
    )  # fmt: skip


def _check(ok: bool, message: str) -> None:
    if not ok:
        raise ParameterError(message)


def config_from_arguments(args: argparse.Namespace, config: SynthConfig) -> SynthConfig:
    """``config`` with the drive options the user gave; a bad value raises a
    ParameterError naming its option."""
    config = dataclasses.replace(config, world=args.world)
    if args.lidar_hz is not None:
        _check(
            math.isfinite(args.lidar_hz) and 0 < args.lidar_hz <= LIDAR_HZ_MAX,
            f"--lidar-hz must be a rate in (0, {LIDAR_HZ_MAX:g}] Hz, got {args.lidar_hz:g}",
        )
        config = dataclasses.replace(config, lidar_hz=args.lidar_hz)
    top = config.speed_max_mps if args.speed_max is None else args.speed_max
    low = config.speed_min_mps if args.speed_min is None else args.speed_min
    for flag, value in (("--speed-max", args.speed_max), ("--speed-min", args.speed_min)):
        if value is not None:
            _check(
                math.isfinite(value) and 0 < value <= SPEED_LIMIT_MPS,
                f"{flag} must be a speed in (0, {SPEED_LIMIT_MPS:g}] m/s, got {value:g}",
            )
    if low > top:
        given = "--speed-min" if args.speed_min is not None else "the default --speed-min"
        _check(False, f"{given} ({low:g} m/s) exceeds --speed-max ({top:g} m/s)")
    config = dataclasses.replace(config, speed_max_mps=top, speed_min_mps=low)
    if args.wheel_error is not None:
        _check(
            math.isfinite(args.wheel_error) and 0 <= args.wheel_error <= WHEEL_ERROR_MAX,
            f"--wheel-error must be a fraction in [0, {WHEEL_ERROR_MAX:g}] (0.01 = 1 %), "
            f"got {args.wheel_error:g}",
        )
        config = config.with_wheel_error(args.wheel_error)
    if args.gyro_bias_deg_h is not None:
        _check(
            math.isfinite(args.gyro_bias_deg_h)
            and 0 <= args.gyro_bias_deg_h <= GYRO_BIAS_MAX_DEG_H,
            f"--gyro-bias-deg-h must be in [0, {GYRO_BIAS_MAX_DEG_H:g}] deg/h, "
            f"got {args.gyro_bias_deg_h:g}",
        )
        config = config.with_gyro_bias_deg_h(args.gyro_bias_deg_h)
    return config
