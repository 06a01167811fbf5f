"""``python -m slam_core.synth OUT --duration 600 --seed 1 [--world grid --lidar-hz 20 ...]``:
write a synthetic drive."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from slam_core.errors import SlamError
from slam_core.synth import SynthConfig, generate_drive
from slam_core.synth.options import add_drive_arguments, config_from_arguments


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m slam_core.synth", description="Generate a synthetic driving log."
    )
    parser.add_argument("out", type=Path, help="dataset folder to write")
    parser.add_argument("--duration", type=float, default=600.0, help="seconds (default 600)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--noiseless", action="store_true", help="all noise and errors off")
    parser.add_argument(
        "--level-lidar", type=int, metavar="BEAMS", help="a level lidar with BEAMS beams"
    )
    add_drive_arguments(parser)
    parser.add_argument("--quiet", action="store_true", help="no progress output")
    args = parser.parse_args(argv)
    config = SynthConfig()
    if args.noiseless:
        config = config.noiseless()
    if args.level_lidar:
        config = config.with_level_lidar(n_beams=args.level_lidar)
    try:
        config = config_from_arguments(args, config)
        report = generate_drive(args.out, args.duration, args.seed, config, progress=not args.quiet)
    except SlamError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
