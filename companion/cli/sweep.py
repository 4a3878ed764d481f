"""`iapf sweep FILE`: Monte Carlo over random ball fields (densities x seeds x escape methods)
on the ideal model, in a local process pool; a table, sweep.csv, sweep.json and sweep.png."""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from companion.cli.common import load_or_report, out_dir_problem

MAX_RUNS = 100_000
ESCAPES = ("none", "rotating")


def register(sub: Any) -> None:
    p = sub.add_parser(
        "sweep",
        help="Monte Carlo: fly a mission over many random ball fields, both escape methods",
        description=(
            "Fly FILE in the ideal-model simulator once per (density, seed, escape method), "
            "with a random ball field of that volume density drawn with that seed (the file's "
            "explicit balls kept; the box is the file's obstacles.random region, else the box "
            "around the starts and the target, 15 m wider and 8 m higher and lower), in a local "
            "process pool. Prints success rate, collisions and path-ratio percentiles per "
            "family and writes sweep.csv (one row per run), sweep.json and sweep.png. Exit 0 "
            "once every run is done, 2 on bad input."
        ),
    )
    p.add_argument("file", type=Path, metavar="FILE", help="mission YAML file")
    p.add_argument(
        "--density",
        type=float,
        nargs="+",
        default=[0.02, 0.05],
        metavar="D",
        help="volume fractions of the box filled with balls, each in [0, 0.5]",
    )
    p.add_argument("--seeds", type=int, default=10, metavar="N", help="seeds per density")
    p.add_argument("--first-seed", type=int, default=1, metavar="S", help="seeds S .. S+N-1")
    p.add_argument(
        "--escape",
        choices=ESCAPES,
        action="append",
        default=None,
        help="escape method, repeatable (default: both)",
    )
    p.add_argument(
        "--radius-range",
        type=float,
        nargs=2,
        default=[3.0, 9.0],
        metavar=("MIN", "MAX"),
        help="ball radii [m] when the file has no obstacles.random",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=os.cpu_count() or 1,
        metavar="J",
        help="worker processes (1: in this process)",
    )
    p.add_argument(
        "--out", type=Path, default=None, metavar="DIR", help="default: runs/<name>-sweep/"
    )
    p.add_argument("--no-plots", action="store_true", help="skip sweep.png")
    p.set_defaults(func=run)


def _bad_input(args: argparse.Namespace) -> str | None:
    if any(not (0.0 <= d <= 0.5) or not math.isfinite(d) for d in args.density):
        return f"--density {args.density}: expected volume fractions in [0, 0.5]"
    if args.seeds < 1:
        return f"--seeds {args.seeds}: expected at least 1"
    if args.first_seed < 0:
        return f"--first-seed {args.first_seed}: expected a seed >= 0"
    lo, hi = args.radius_range
    if not (0.0 < lo <= hi) or not math.isfinite(hi):
        return f"--radius-range {lo} {hi}: expected 0 < MIN <= MAX"
    if args.jobs < 1:
        return f"--jobs {args.jobs}: expected at least 1"
    n = len(args.density) * args.seeds * len(args.escape or ESCAPES)
    if n > MAX_RUNS:
        return f"{n} runs: expected at most {MAX_RUNS} (fewer densities, seeds or methods)"
    return None


def run(args: argparse.Namespace) -> int:
    from companion.mission import parse_mission
    from companion.mission.yamlread import compose, construct, read_text
    from companion.report.sweep import aggregate, default_field, jobs, scenario

    why = _bad_input(args)
    if why is not None:
        print(f"iapf sweep: {why}", file=sys.stderr)
        return 2
    mission = load_or_report(args.file)
    if mission is None:
        return 2
    doc = construct(compose(read_text(args.file)))  # valid: load_or_report parsed it
    points = [v.start_m for v in mission.vehicles] + [mission.target_m]
    field = default_field(doc, points, (args.radius_range[0], args.radius_range[1]))
    # the first seed of each density must build (a box with no room says so now, not N times)
    from companion.errors import MissionError

    for density in args.density:
        try:
            parse_mission(scenario(doc, field, density, args.first_seed), source=str(args.file))
        except MissionError as exc:
            for problem in exc.problems:
                print(f"{args.file} [density {density:g}]: {problem}", file=sys.stderr)
            return 2
    out_dir: Path = args.out or Path("runs") / f"{mission.name}-sweep"
    why = out_dir_problem(out_dir)
    if why is not None:
        print(f"iapf sweep: {why}", file=sys.stderr)
        return 2

    seeds = range(args.first_seed, args.first_seed + args.seeds)
    todo = jobs(doc, field, args.density, seeds, args.escape or ESCAPES, str(args.file))
    err = Console(stderr=True, highlight=False)
    started = time.perf_counter()
    rows = _run_all(todo, args.jobs, err)
    wall = time.perf_counter() - started
    table = aggregate(rows)
    cpu = sum(float(r["wall_time_s"] or 0.0) for r in rows)

    out = Console(highlight=False)
    out.print(family_table(mission.name, table))
    out.print(
        f"{len(rows)} runs in {wall:.1f} s wall on {args.jobs} process(es); "
        f"one process would take about {cpu:.1f} s (the runs' own times added up)"
    )
    _write_csv(out_dir / "sweep.csv", rows)
    meta = {
        "mission": mission.name,
        "file": str(args.file),
        "field": {
            "region_min_m": list(field.region_min_m),
            "region_max_m": list(field.region_max_m),
            "radius_range_m": list(field.radius_range_m),
            "counts": {f"{d:g}": field.count_for(d) for d in args.density},
        },
        "jobs": args.jobs,
        "wall_time_s": wall,
        "sum_of_run_times_s": cpu,
        "families": table,
        "runs": rows,
    }
    (out_dir / "sweep.json").write_text(json.dumps(meta, indent=1) + "\n", encoding="utf-8")
    if not args.no_plots:
        plot_families(out_dir / "sweep.png", table, rows)
    out.print(
        f"results in {out_dir}/ (sweep.csv, sweep.json{'' if args.no_plots else ', sweep.png'})"
    )
    return 0


def _run_all(todo: list[Any], n_jobs: int, console: Console) -> list[dict[str, Any]]:
    """Every job's row, in job order, with a progress bar on a terminal."""
    from companion.report.sweep import run_one

    columns = (
        TextColumn("sweep"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("success {task.fields[ok]}"),
        TimeElapsedColumn(),
    )
    rows: list[dict[str, Any] | None] = [None] * len(todo)
    with Progress(*columns, console=console, transient=True,
                  disable=not console.is_terminal) as bar:  # fmt: skip
        task = bar.add_task("sweep", total=len(todo), ok=0)
        ok = 0

        def done(i: int, row: dict[str, Any]) -> None:
            nonlocal ok
            rows[i] = row
            ok += bool(row["success"])
            bar.update(task, advance=1, ok=ok)

        if n_jobs == 1:
            for i, job in enumerate(todo):
                done(i, run_one(job))
        else:
            with ProcessPoolExecutor(max_workers=n_jobs) as pool:
                pending: dict[Future[dict[str, Any]], int] = {
                    pool.submit(run_one, job): i for i, job in enumerate(todo)
                }
                while pending:
                    finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                    for fut in finished:
                        done(pending.pop(fut), fut.result())
    return [r for r in rows if r is not None]


def _fmt(x: float | None, digits: int = 2) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def family_table(name: str, table: list[dict[str, Any]]) -> Table:
    t = Table(title=f"{name}: sweep (success = reached, no collision)", title_justify="left")
    for col, justify in (
        ("density", "right"),
        ("escape", "left"),
        ("runs", "right"),
        ("success", "right"),
        ("strict", "right"),
        ("coll. runs", "right"),
        ("path ratio p50 / p90", "right"),
        ("max err p50 / p90 [m]", "right"),
        ("stops", "left"),
    ):
        t.add_column(col, justify=justify)  # type: ignore[arg-type]
    for f in table:
        rate = f["success_rate"]
        t.add_row(
            f"{f['density']:g}",
            f["escape"],
            str(f["runs"]),
            f"{f['success']} ({100 * rate:.0f} %)" if rate is not None else "-",
            str(f["strict_reached"]),
            str(f["runs_with_collision"]),
            f"{_fmt(f['path_ratio_p50'])} / {_fmt(f['path_ratio_p90'])}",
            f"{_fmt(f['max_tracking_error_p50_m'], 1)} / {_fmt(f['max_tracking_error_p90_m'], 1)}",
            " ".join(f"{k} {v}" for k, v in sorted(f["stop_reasons"].items())),
        )
    return t


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    from companion.report.sweep import ROW_KEYS

    with path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=list(ROW_KEYS))
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r[k] is None else r[k]) for k in ROW_KEYS})


def plot_families(path: Path, table: list[dict[str, Any]], rows: list[dict[str, Any]]) -> None:
    """Success rate and the reached runs' path ratios per family, side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [f"{f['density']:g}\n{f['escape']}" for f in table]
    fig, (a, b) = plt.subplots(1, 2, figsize=(max(6.0, 1.2 * len(table) + 3.0), 4.0))
    a.bar(range(len(table)), [100.0 * (f["success_rate"] or 0.0) for f in table])
    a.set_xticks(range(len(table)), labels)
    a.set_ylim(0.0, 100.0)
    a.set_ylabel("success [%]")
    a.set_xlabel("density / escape")
    ratios = [
        [
            r["path_length_ratio"]
            for r in rows
            if r["reached"]
            and (r["density"], r["escape"]) == (f["density"], f["escape"])
            and isinstance(r["path_length_ratio"], float)
        ]
        for f in table
    ]
    b.boxplot([x if x else [math.nan] for x in ratios])
    b.set_xticks(range(1, len(table) + 1), labels)
    b.set_ylabel("leader path / straight line")
    b.set_xlabel("density / escape")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
