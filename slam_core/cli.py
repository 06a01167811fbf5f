"""The ``slam`` command line: generate, inspect, dead-reckon, evaluate, run and submit."""

from __future__ import annotations

import argparse
import json
import sys
import types
import typing
from pathlib import Path
from typing import Any

from slam_core.errors import SlamError


def _print_json(obj: object) -> None:
    print(json.dumps(obj, indent=2))


# ---------------------------------------------------------------- model <-> argparse
def add_model_arguments(
    parser: argparse.ArgumentParser, model: type[Any], prefix: str = ""
) -> None:
    """One ``--option`` per field of a pydantic model, typed from its annotation; nested
    models give ``--outer-inner`` options."""
    from pydantic import BaseModel

    for name, info in model.model_fields.items():
        dest = prefix + name
        flag = "--" + dest.replace("__", "-").replace("_", "-")
        annotation = info.annotation
        if isinstance(annotation, type) and issubclass(annotation, BaseModel):
            add_model_arguments(parser, annotation, dest + "__")
            continue
        origin = typing.get_origin(annotation)
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        optional = origin in (typing.Union, types.UnionType) and len(args) == 1
        if optional:
            annotation, origin = args[0], typing.get_origin(args[0])
            args = list(typing.get_args(annotation))
        help_text = (info.description or "") + f" (default: {info.default})"
        if annotation is bool:
            parser.add_argument(
                flag, dest=dest, action=argparse.BooleanOptionalAction, default=None, help=help_text
            )
        elif origin is typing.Literal:
            parser.add_argument(
                flag, dest=dest, choices=[str(a) for a in args], default=None, help=help_text
            )
        elif annotation in (int, float, str):
            kind = _or_none(annotation) if optional else annotation
            extra = " ('none' to unset)" if optional else ""
            parser.add_argument(flag, dest=dest, type=kind, default=None, help=help_text + extra)
        else:  # tuples, lists: JSON on the command line
            parser.add_argument(
                flag, dest=dest, type=json.loads, default=None, help=help_text + " [JSON]"
            )


_UNSET = object()


def _or_none(kind: type[Any]) -> Any:
    def parse(text: str) -> Any:
        return _UNSET if text.lower() in ("none", "null") else kind(text)

    parse.__name__ = kind.__name__
    return parse


def model_values(args: argparse.Namespace) -> dict[str, Any]:
    """The model options the user gave, nested by ``__`` (the rest keep their defaults)."""
    values: dict[str, Any] = {}
    for dest, value in vars(args).items():
        if value is None or dest in ("func", "command"):
            continue
        *outer, leaf = dest.split("__")
        node = values
        for part in outer:
            node = node.setdefault(part, {})
        node[leaf] = None if value is _UNSET else value
    return values


def model_from_args(model: type[Any], args: argparse.Namespace) -> Any:
    """Build the model from the options the user gave; validation errors become a
    ParameterError naming each option and its problem."""
    from pydantic import ValidationError

    from slam_core.errors import ParameterError

    given = {k: v for k, v in model_values(args).items() if k in model.model_fields}
    try:
        return model(**given)
    except ValidationError as exc:
        problems = "; ".join(
            f"--{'-'.join(str(p) for p in e['loc']).replace('_', '-')}: {e['msg']}"
            for e in exc.errors()
        )
        raise ParameterError(problems) from None


# ---------------------------------------------------------------- commands
def cmd_synth(args: argparse.Namespace) -> int:
    from slam_core.synth import SynthConfig, generate_drive
    from slam_core.synth.options import config_from_arguments

    config = config_from_arguments(args, SynthConfig(stereo_images=args.stereo))
    report = generate_drive(
        Path(args.out), args.duration, args.seed, config=config, progress=not args.quiet
    )
    if not args.quiet:
        _print_json(report)
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    from slam_core.io.dataset import dataset_facts, open_dataset

    facts = dataset_facts(open_dataset(args.dataset))
    _print_json(facts)
    return 0


def cmd_deadreckon(args: argparse.Namespace) -> int:
    from slam_core.io.dataset import open_dataset
    from slam_core.io.tum import write_tum
    from slam_core.motion import odometry_of
    from slam_core.plotting import plot_paths

    ds = open_dataset(args.dataset)
    odometry = odometry_of(ds)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_tum(out / "dead_reckoning.tum", odometry)
    paths = {"dead reckoning": odometry}
    if ds.ground_truth is not None:
        paths["ground truth"] = ds.ground_truth
    plot_paths(out / "dead_reckoning.png", paths, title=f"Dead reckoning: {ds.root.name}")
    print(
        f"wrote {out / 'dead_reckoning.tum'} ({len(odometry)} poses) and "
        f"{out / 'dead_reckoning.png'}"
    )
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from slam_core.io.tum import read_tum
    from slam_core.metrics import trajectory_error

    result = trajectory_error(read_tum(Path(args.estimate)), read_tum(Path(args.reference)))
    if args.json:
        _print_json(result)
        return 0
    print(f"poses matched: {result['n']}")
    for key in ("raw", "aligned"):
        stats = result[key]
        assert isinstance(stats, dict)
        label = "no alignment" if key == "raw" else "SE(2)-aligned"
        print(
            f"ATE {label:>13}: rmse {stats['rmse']:.3f} m  mean {stats['mean']:.3f} m  "
            f"max {stats['max']:.3f} m"
        )
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from slam_core.config import RunParams
    from slam_core.pipeline import run_slam

    params = model_from_args(RunParams, args)
    summary = run_slam(Path(args.dataset), Path(args.out), params, progress=not args.quiet)
    if not args.quiet:
        _print_json({k: summary[k] for k in ("timings", "error") if k in summary})
        print(f"artefacts in {args.out}")
    return 0


def cmd_convert(args: argparse.Namespace) -> int:
    from slam_core.io.convert import convert_carmen
    from slam_core.odometry import DriftModel

    drift = None
    if args.drift:
        drift = DriftModel(
            scale_error=args.scale_error,
            yaw_bias=args.yaw_bias,
            distance_noise=args.distance_noise,
            yaw_noise=args.yaw_noise,
        )
    report = convert_carmen(Path(args.log), Path(args.out), drift=drift, seed=args.seed)
    _print_json(report)
    return 0


def _drift_defaults() -> dict[str, float]:
    from slam_core.odometry import DriftModel

    return dict(DriftModel().__dict__)


def build_parser() -> argparse.ArgumentParser:
    from slam_core.synth.options import add_drive_arguments

    parser = argparse.ArgumentParser(prog="slam", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("synth", help="generate a drive with ground truth in the dataset layout")
    p.add_argument("out")
    p.add_argument("--duration", type=float, default=300.0, help="seconds (default 300)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--stereo",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="render stereo image pairs (about 1 per second) and the true ground colour "
        "(default: on; --no-stereo for lidar, encoders and gyro only)",
    )
    add_drive_arguments(p)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("info", help="counts, rates, duration, extent and problems of a dataset")
    p.add_argument("dataset")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("deadreckon", help="dead-reckoned trajectory (TUM) and a plot")
    p.add_argument("dataset")
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_deadreckon)

    p = sub.add_parser("eval", help="absolute trajectory error of EST against REF (TUM files)")
    p.add_argument("estimate")
    p.add_argument("reference")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("convert", help="write another log format in the dataset layout")
    p.add_argument("format", choices=["carmen"])
    p.add_argument("log", help="CARMEN log (plain or .gz)")
    p.add_argument("out")
    p.add_argument(
        "--drift",
        action="store_true",
        help="derive drifting wheel odometry and gyro instead of exact ones",
    )
    defaults = _drift_defaults()
    p.add_argument("--scale-error", type=float, default=defaults["scale_error"])
    p.add_argument("--yaw-bias", type=float, default=defaults["yaw_bias"], help="rad/s")
    p.add_argument("--distance-noise", type=float, default=defaults["distance_noise"])
    p.add_argument("--yaw-noise", type=float, default=defaults["yaw_noise"], help="rad/sqrt(s)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_convert)

    p = sub.add_parser("run", help="particle-filter SLAM on a dataset")
    p.add_argument("dataset")
    p.add_argument("--out", required=True)
    p.add_argument("--quiet", action="store_true")
    try:
        from slam_core.config import RunParams

        add_model_arguments(p, RunParams)
    except ImportError:  # engine not installed in this build
        pass
    p.set_defaults(func=cmd_run)

    try:
        from service.client_cli import add_client_commands

        add_client_commands(sub)
    except ImportError:
        pass
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except SlamError as exc:
        print(f"slam {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # output piped into head and the like
        return 0
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
