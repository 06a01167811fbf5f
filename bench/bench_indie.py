"""Accuracy of the product on drives from the independent simulator (bench/indie_sim.py).

Each cell (world x lidar rate x seed) is generated once and cached by its arguments, then
the product is run exactly as a user runs it: ``slam run DRIVE --out RUN`` with no options,
so the product picks its own defaults from the data (``--fast`` adds only the output options
that skip frames and video; anything after ``--`` is passed through to ``slam run``). The
row of a cell comes from the run's ``summary.json``: SLAM and dead-reckoning ATE against the
drive's ground truth after SE(2) alignment, the SLAM's raw ATE, its RPE over 100 m, and
whether the cell meets the project's target (aligned <= 10 % of dead reckoning and < 1 m,
raw < 2 m).

    .venv/bin/python bench/bench_indie.py --worlds blocks --hz 20 --seeds 0 1 2
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import indie_sim  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
FAST_OPTIONS = ["--frame-every", "0", "--no-video"]


def slam_binary() -> str:
    local = REPO / ".venv" / "bin" / "slam"
    found = str(local) if local.is_file() else shutil.which("slam")
    if not found:
        raise SystemExit("no slam executable (install the project into .venv)")
    return found


@dataclass(frozen=True)
class Drive:
    """One cell's drive: the simulator's arguments."""

    world: str
    hz: float
    seed: int
    duration: float
    speed: float
    wheel_error_pct: float
    gyro_bias_deg_h: float
    stops: bool = True

    @property
    def key(self) -> str:
        return (
            f"{self.world}_hz{self.hz:g}_s{self.seed}_d{self.duration:g}_v{self.speed:g}"
            f"_w{self.wheel_error_pct:g}_g{self.gyro_bias_deg_h:g}"
            + ("" if self.stops else "_nostop")
        )


def ensure_drive(cache: Path, d: Drive) -> tuple[Path, float | None]:
    """The cached drive folder and its generation time (None when it was cached)."""
    final = cache / d.key
    if (final / "indie.json").is_file():
        return final, None
    tmp = cache / f".{d.key}.partial"
    shutil.rmtree(tmp, ignore_errors=True)
    started = time.perf_counter()
    indie_sim.simulate(
        tmp,
        d.world,
        d.duration,
        d.hz,
        d.speed,
        d.wheel_error_pct,
        d.gyro_bias_deg_h,
        d.seed,
        stops=d.stops,
    )
    shutil.rmtree(final, ignore_errors=True)
    tmp.rename(final)  # complete drives only
    return final, time.perf_counter() - started


def _get(d: Any, *keys: str) -> Any:
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def run_cell(drive: Path, run_dir: Path, extra: list[str]) -> dict[str, Any]:
    """``slam run`` on one drive; the figures of its summary.json (or the error)."""
    shutil.rmtree(run_dir, ignore_errors=True)
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    cmd = [slam_binary(), "run", str(drive), "--out", str(run_dir), *extra]
    started = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - started
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir.parent / f"{run_dir.name}.log").write_text(
        f"$ {' '.join(cmd)}\n--- stdout\n{proc.stdout}\n--- stderr\n{proc.stderr}"
    )
    row: dict[str, Any] = {"command": " ".join(cmd), "exit": proc.returncode, "wall_s": wall}
    summary_path = run_dir / "summary.json"
    if proc.returncode != 0 or not summary_path.is_file():
        lines = [ln for ln in (proc.stderr + proc.stdout).splitlines() if "scan/s" not in ln]
        row["error"] = " | ".join(lines[-5:])
        return row
    s = json.loads(summary_path.read_text())
    te = s.get("trajectory_error", {})
    row.update(
        slam_aligned=_get(te, "slam", "aligned", "rmse"),
        dr_aligned=_get(te, "dead_reckoning", "aligned", "rmse"),
        ratio=_get(te, "slam_over_dead_reckoning"),
        slam_raw=_get(te, "slam", "raw", "rmse"),
        dr_raw=_get(te, "dead_reckoning", "raw", "rmse"),
        rpe_pct=_get(te, "slam", "rpe_100m", "translation_pct"),
        rpe_deg=_get(te, "slam", "rpe_100m", "rotation_deg_per_100m"),
        profile=_get(s, "profile", "name"),
        loops=_get(s, "filter", "loop_closure", "accepted"),
        engine_s=_get(s, "timings_s", "total"),
    )
    if row["ratio"] is None and row["slam_aligned"] and row["dr_aligned"]:
        row["ratio"] = row["slam_aligned"] / row["dr_aligned"]
    al, dr, raw = row["slam_aligned"], row["dr_aligned"], row["slam_raw"]
    row["meets"] = (
        None if None in (al, dr, raw) else bool(al <= 0.1 * dr and al < 1.0 and raw < 2.0)
    )
    return row


def _fmt(v: Any, spec: str) -> str:
    return "-" if v is None else format(v, spec)


HEADER = (
    f"{'world':7} {'Hz':>4} {'seed':>4} {'SLAM al':>8} {'DR al':>7} {'ratio':>6} "
    f"{'SLAM raw':>8} {'RPE %':>6} {'gen s':>6} {'run s':>6} {'loops':>5} target"
)


def format_row(r: dict[str, Any]) -> str:
    head = f"{r['world']:7} {r['hz']:>4g} {r['seed']:>4}"
    if "error" in r:
        return f"{head} ERROR exit {r['exit']}: {r['error']}"
    target = {True: "yes", False: "NO", None: "?"}[r["meets"]]
    return (
        f"{head} {_fmt(r['slam_aligned'], '8.3f')} {_fmt(r['dr_aligned'], '7.3f')} "
        f"{_fmt(r['ratio'], '6.3f')} {_fmt(r['slam_raw'], '8.3f')} "
        f"{_fmt(r['rpe_pct'], '6.3f')} {_fmt(r['gen_s'], '6.1f')} {r['wall_s']:6.1f} "
        f"{_fmt(r['loops'], '5d')} {target}"
    )


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    extra: list[str] = []
    if "--" in argv:
        cut = argv.index("--")
        argv, extra = argv[:cut], argv[cut + 1 :]
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--worlds", nargs="+", default=["blocks", "campus"], choices=["blocks", "campus"]
    )
    ap.add_argument("--hz", nargs="+", type=float, default=[20.0, 100.0])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--speed", type=float, default=10.0)
    ap.add_argument("--wheel-error-pct", type=float, default=0.3)
    ap.add_argument("--gyro-bias-deg-h", type=float, default=10.0)
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "indie_cache")
    ap.add_argument("--out", type=Path, default=Path(tempfile.gettempdir()) / "indie_runs")
    ap.add_argument("--no-stops", action="store_true", help="drives that never stand still")
    ap.add_argument("--fast", action="store_true", help="no frames, no video (saves time)")
    ap.add_argument("--json-out", type=Path)
    a = ap.parse_args(argv)
    a.cache.mkdir(parents=True, exist_ok=True)
    opts = (FAST_OPTIONS if a.fast else []) + extra
    rows = []
    print(HEADER, flush=True)
    for world in a.worlds:
        for hz in a.hz:
            for seed in a.seeds:
                cell = Drive(
                    world,
                    hz,
                    seed,
                    a.duration,
                    a.speed,
                    a.wheel_error_pct,
                    a.gyro_bias_deg_h,
                    not a.no_stops,
                )
                drive, gen = ensure_drive(a.cache, cell)
                key = drive.name
                row = {
                    "world": world,
                    "hz": hz,
                    "seed": seed,
                    "drive": str(drive),
                    "gen_s": gen,
                    **run_cell(drive, a.out / key, opts),
                }
                rows.append(row)
                print(format_row(row), flush=True)
                if a.json_out:
                    a.json_out.write_text(json.dumps(rows, indent=1))
    met = sum(1 for r in rows if r.get("meets"))
    print(
        f"{met} of {len(rows)} cells meet the target (aligned <= 10 % of dead reckoning "
        f"and < 1 m, raw < 2 m)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
