"""The core's ``slam`` commands: generate, inspect, dead-reckon, evaluate, convert and run.

The ``slam`` console script (:mod:`slam_cli`, above the core and the service) adds the
service client's commands (submit, jobs, status, download) through ``extra_commands``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import types
import typing
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ValidationError

from slam_core import __version__
from slam_core.config import RunParams
from slam_core.errors import ParameterError, SlamError
from slam_core.io.convert import convert_carmen
from slam_core.io.dataset import dataset_facts, open_dataset
from slam_core.io.tum import read_tum, write_tum
from slam_core.metrics import relative_pose_error_if_long, trajectory_error
from slam_core.motion import odometry_of
from slam_core.odometry import DriftModel
from slam_core.plotting import plot_paths
from slam_core.profiles import dataset_profile
from slam_core.synth.options import add_drive_arguments

# Commands join the parser through these (the ``slam`` entry point above the core adds the
# service client's; the core does not import the service).
AddCommands = Callable[[Any], None]


def _print_json(obj: object) -> None:
    print(json.dumps(obj, indent=2))


# ---------------------------------------------------------------- model <-> argparse
# The --help sections of the RunParams options; a field not named here is a filter option.
HELP_GROUPS: dict[str, tuple[str, ...]] = {
    "input": (
        "scan_stride", "max_scans", "min_range", "max_range", "z_min", "z_max", "min_points",
        "max_speed", "max_yaw_rate",
    ),
    "map": (
        "resolution", "tile_size", "log_odds_hit", "log_odds_free", "log_odds_clamp", "free_stop",
    ),
    "texture": ("texture",),
    "output": ("frame_every", "frame_max_side", "video", "video_fps", "rerun"),
}  # fmt: skip
GROUP_TITLES = {
    "input": "input: which scans and points are used",
    "filter": "filter: particles, observation model, resampling, motion noise, back end",
    "map": "map: the occupancy grid",
    "texture": "texture: the road texture from the stereo images",
    "output": "output: frames, video, recording",
}
_GROUP_OF = {name: group for group, names in HELP_GROUPS.items() for name in names}


def _groups(parser: argparse.ArgumentParser) -> dict[str, Any]:
    return {key: parser.add_argument_group(title) for key, title in GROUP_TITLES.items()}


def add_model_arguments(
    parser: argparse.ArgumentParser,
    model: type[Any],
    prefix: str = "",
    groups: dict[str, Any] | None = None,
) -> None:
    """One ``--option`` per field of a pydantic model, typed from its annotation, in the
    ``--help`` sections of ``HELP_GROUPS``; nested models give ``--outer-inner`` options."""
    groups = groups if groups is not None else _groups(parser)
    for name, info in model.model_fields.items():
        dest = prefix + name
        flag = "--" + dest.replace("__", "-").replace("_", "-")
        target = groups[_GROUP_OF.get(dest.split("__")[0], "filter")]
        annotation = info.annotation
        if isinstance(annotation, type) and issubclass(annotation, BaseModel):
            add_model_arguments(parser, annotation, dest + "__", groups)
            continue
        origin = typing.get_origin(annotation)
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        optional = origin in (typing.Union, types.UnionType) and len(args) == 1
        if optional:
            annotation, origin = args[0], typing.get_origin(args[0])
            args = list(typing.get_args(annotation))
        help_text = (info.description or "") + f" (default: {info.default})"
        if annotation is bool:
            target.add_argument(
                flag, dest=dest, action=argparse.BooleanOptionalAction, default=None, help=help_text
            )
        elif origin is typing.Literal:
            target.add_argument(
                flag, dest=dest, choices=[str(a) for a in args], default=None, help=help_text
            )
        elif annotation in (int, float, str):
            kind = _or_none(annotation) if optional else annotation
            extra = " ('none' to unset)" if optional else ""
            metavar = annotation.__name__.upper() + ("|none" if optional else "")
            target.add_argument(
                flag, dest=dest, type=kind, default=None, metavar=metavar, help=help_text + extra
            )
        else:  # tuples, lists: JSON on the command line
            target.add_argument(
                flag, dest=dest, type=json.loads, default=None, metavar="JSON", help=help_text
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


def read_params_file(path: Path) -> dict[str, Any]:
    """The run parameters in a JSON or YAML file (the API's ``params`` object)."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise ParameterError(f"--params {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ParameterError(f"--params {path}: not a text file") from None
    try:
        # JSON is YAML, but JSON's own parser gives the better message for a .json file.
        data = json.loads(text) if path.suffix.lower() == ".json" else yaml.safe_load(text)
    except json.JSONDecodeError as exc:
        raise ParameterError(f"{path}, line {exc.lineno}: {exc.msg}") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f", line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ParameterError(f"{path}{where}: {problem}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ParameterError(f"{path}: expected a mapping of parameter names to values")
    return data


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def _given(values: dict[str, Any], loc: tuple[Any, ...]) -> bool:
    node: Any = values
    for part in loc:
        if not isinstance(node, dict) or part not in node:
            return False
        node = node[part]
    return True


def model_from_args(model: type[Any], args: argparse.Namespace) -> Any:
    """Build the model from ``--params FILE`` (if given) with the options the user gave on
    top; validation errors become a ParameterError naming each option (or the file and
    the field) and its problem."""
    params_file = getattr(args, "params", None)
    from_file = read_params_file(Path(params_file)) if params_file else {}
    options = {k: v for k, v in model_values(args).items() if k in model.model_fields}
    try:
        return model(**_merge(from_file, options))
    except ValidationError as exc:
        problems = []
        for e in exc.errors():
            loc = tuple(e["loc"])
            if _given(options, loc) or not params_file:
                where = "--" + "-".join(str(p) for p in loc).replace("_", "-")
            else:
                where = f"{params_file}: {'.'.join(str(p) for p in loc)}"
            problems.append(f"{where}: {e['msg']}")
        raise ParameterError("; ".join(problems)) from None


def add_params_file_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--params",
        metavar="FILE",
        default=None,
        help="run parameters from a JSON or YAML file (the API's params object); "
        "options given on the command line override it",
    )


# ---------------------------------------------------------------- commands
def cmd_synth(args: argparse.Namespace) -> int:
    # deferred: the generator (numba, OpenCV) is a tool above the core, loaded only to use it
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
    dataset = open_dataset(args.dataset)
    facts = dataset_facts(dataset)
    facts["profile"] = dataset_profile(dataset).to_json()
    _print_json(facts)
    return 0


def cmd_deadreckon(args: argparse.Namespace) -> int:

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
    estimate, reference = read_tum(Path(args.estimate)), read_tum(Path(args.reference))
    result = trajectory_error(estimate, reference)
    rpe = relative_pose_error_if_long(estimate, reference, args.delta)
    result["rpe"] = rpe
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
    if rpe is None:
        print(f"RPE: the reference travels less than {args.delta:g} m")
    else:
        print(
            f"RPE per {args.delta:g} m: translation {rpe['translation_pct']:.3f} %  "
            f"rotation {rpe['rotation_deg_per_100m']:.4f} deg/100 m  ({rpe['pairs']} pairs)"
        )
    return 0


def writable_folder(path: Path, option: str = "--out") -> Path:
    """Create ``path`` (and parents) now, so a mistake is told before minutes of work."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".slam-write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        reason = exc.strerror or str(exc)
        if isinstance(exc, FileExistsError | NotADirectoryError):
            reason = "a file is in the way (a folder is needed)"
        raise ParameterError(f"{option} {path}: cannot write there: {reason}") from None
    return path


def run_report(summary: dict[str, Any], out: Path) -> list[str]:
    """A few lines for a person: scans and time, the trajectory error, where the files are."""
    timings = summary.get("timings_s", {})
    total = float(timings.get("total", 0.0)) + float(timings.get("artifacts", 0.0))
    scans = int(summary.get("scans_processed", 0))
    rate = f" ({scans / total:.0f} scans/s)" if total > 0 else ""
    lines = [f"{scans} scans in {total:.1f} s{rate}"]
    error = summary.get("trajectory_error")
    if error:
        slam = error["slam"]["aligned"]["rmse"]
        dead = error["dead_reckoning"]["aligned"]["rmse"]
        lines.append(
            f"trajectory error (RMSE after SE(2) alignment): SLAM {slam:.3f} m, "
            f"dead reckoning {dead:.3f} m"
        )
    else:
        lines.append("trajectory error: no ground truth in this dataset")
    bad = {k: v for k, v in summary.get("bad_input", {}).items() if v}
    if bad:
        lines.append("skipped: " + ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in bad.items()))
    texture = summary.get("texture")
    if texture and "error" in texture:
        lines.append(f"texture: {texture['error']}")
    names = sorted(Path(f).name for f in summary.get("files", []))
    lines.append(f"{len(names)} files in {out}: " + ", ".join(names))
    lines.append(f"the map: {out / 'occupancy.png'}; all facts: {out / 'summary.json'}")
    return lines


def cmd_run(args: argparse.Namespace) -> int:
    from slam_core.pipeline import run_slam  # deferred: compiles numba kernels on import

    params = model_from_args(RunParams, args)
    out = writable_folder(Path(args.out))
    summary = run_slam(Path(args.dataset), out, params, progress=not args.quiet)
    if not args.quiet:
        print("\n".join(run_report(summary, out)))
    return 0


def cmd_convert(args: argparse.Namespace) -> int:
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
    return dict(DriftModel().__dict__)


EPILOG = """exit status: 0 done; 2 bad input or usage (a file, an option, a parameter, or a
request the server refused as invalid); 3 the server is unreachable or refused the key;
4 the job ended failed or canceled; 1 a bug (please report it; SLAM_DEBUG=1 shows the
traceback); 130 interrupted."""


def build_parser(extra_commands: Sequence[AddCommands] = ()) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="slam",
        description="Particle-filter SLAM on driving logs.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"slam {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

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
    # --world, --lidar-hz, speeds, wheel and gyro errors (options.py imports no kernels)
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
    p.add_argument(
        "--delta", type=float, default=100.0, metavar="M", help="RPE pair spacing (default 100 m)"
    )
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

    p = sub.add_parser(
        "run",
        help="particle-filter SLAM on a dataset",
        usage="slam run DATASET --out DIR [--params FILE] [options]",
        epilog=EPILOG,
    )
    p.add_argument("dataset", metavar="DATASET", help="folder, .zip, .tar.gz or CARMEN log")
    p.add_argument("--out", required=True, metavar="DIR", help="folder for the artefacts")
    p.add_argument("--quiet", action="store_true", help="no progress bars, no report")
    add_params_file_option(p)
    add_model_arguments(p, RunParams)
    p.set_defaults(func=cmd_run)

    for add in extra_commands:
        add(sub)
    return parser


def main(argv: list[str] | None = None, extra_commands: Sequence[AddCommands] = ()) -> int:
    """The core's commands (``python -m slam_core``), and ``extra_commands`` when the
    ``slam`` entry point (:mod:`slam_cli`) adds the client's."""
    args = build_parser(extra_commands).parse_args(argv)
    name = f"slam {args.command}"
    try:
        return int(args.func(args))
    except SlamError as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # output piped into head and the like
        return 0
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except OSError as exc:  # a file named on the command line: missing, unreadable, ...
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"{name}: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except Exception as exc:
        if os.environ.get("SLAM_DEBUG"):
            raise
        print(
            f"{name}: internal error (a bug, please report it; SLAM_DEBUG=1 shows the "
            f"traceback): {type(exc).__name__}: {exc}",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
