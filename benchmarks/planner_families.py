"""Planner families: does the planner hold beyond the missions it was tuned on?

Builds scenario families programmatically (through the mission schema), flies each in the
ideal-model simulator with escape ``none`` (traditional APF) and ``rotating`` (IAPF), and prints
the success rate per family for both. Success = the leader reached the target with the
followers in their slots (the core's arrived test) and no collision (vehicle-obstacle contact or
two vehicles closer than the mission's minimum separation).

The families are companion/report/families.py's (also ``iapf sweep FILE --family NAME``,
which flies them with FILE's settings); this benchmark flies them with the paper mission's
settings and prints both methods side by side.

    python benchmarks/planner_families.py [--jobs N] [--json FILE] [--reports DIR] [--only F]
        [--method M] [--max-per-family K] [--set KEY=YAML]

Failing runs (and, with --all-reports, every run) get a full report folder with plots under
--reports (default runs/planner_families/).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from pathlib import Path
from typing import Any

import yaml

from companion.report.families import (
    FAMILIES,
    Scenario,
    final_slot_clearance_m,
    mission_doc,
)
from companion.report.sweep import apply_overrides

REPO = Path(__file__).resolve().parent.parent
BASE_MISSION = REPO / "missions" / "paper_local_minimum.yaml"
METHODS = ("none", "rotating")


# ---------------------------------------------------------------- missions


def base_mission() -> dict[str, Any]:
    """The paper mission's gains, limits, escape, tolerances and sim settings (or defaults);
    the escape's guide is the planner's default (the paper's file turns it off to show the
    rotating field alone; ``--set escape.guide=false`` does that here)."""
    if BASE_MISSION.exists():
        data = yaml.safe_load(BASE_MISSION.read_text())
        base = {
            k: data[k]
            for k in ("origin", "gains", "limits", "escape", "tolerances", "sim", "graph")
            if k in data
        }
        if isinstance(base.get("escape"), dict):
            base["escape"].pop("guide", None)
        return base
    return {"origin": {"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488.0}}


# ---------------------------------------------------------------- running


def run_one(job: tuple[Scenario, str, str | None, bool, list[str]]) -> dict[str, Any]:
    from companion.mission import parse_mission
    from companion.report.simrun import run_simulation
    from companion.report.writer import build_summary, write_report

    sc, method, reports, all_reports, overrides = job
    data = apply_overrides(mission_doc(sc, base_mission()), overrides)
    mission = parse_mission(data, source=sc.name)
    run = run_simulation(mission, "rotating" if method == "rotating" else "none")
    mission, wall, fields = run.mission, run.wall_time_s, run.report_fields()
    summary = build_summary(mission, run.trajectory, wall_time_s=wall, **fields)
    success = bool(summary["reached"]) and summary["collisions"] == 0
    report_dir = None
    if reports is not None and (all_reports or not success):
        report_dir = str(Path(reports) / f"{mission.name}-{method}")
        write_report(Path(report_dir), mission, run.trajectory, wall_time_s=wall, **fields)
    keys = (
        "reached",
        "time_to_goal_s",
        "collisions",
        "min_clearance_m",
        "min_separation_m",
        "final_distance_to_target_m",
        "final_tracking_error_m",
        "max_tracking_error_m",
        "path_length_ratio",
        "shortest_path_m",
        "path_ratio_vs_shortest",
        "strict_reached",
        "escape_activations",
        "escape_duration_s",
        "obstructed_slots",
        "stop_reason",
        "sim_time_s",
        "wall_time_s",
    )
    return {
        "family": sc.family,
        "scenario": sc.name,
        "method": method,
        "success": success,
        "n_obstacles": summary["n_obstacles"],
        "final_slot_clearance_m": final_slot_clearance_m(mission),
        **{k: summary.get(k) for k in keys},
        "report": report_dir,
    }


def aggregate(rows: list[dict[str, Any]]) -> dict[str, dict[str, dict[str, Any]]]:
    table: dict[str, dict[str, dict[str, Any]]] = {}
    families = sorted({r["family"] for r in rows}, key=list(FAMILIES).index) + ["all"]
    for fam in families:
        table[fam] = {}
        for method in METHODS:
            sel = [r for r in rows if r["method"] == method and fam in ("all", r["family"])]
            times = [r["time_to_goal_s"] for r in sel if r["reached"]]
            vs = sorted(r["path_ratio_vs_shortest"] for r in sel if r["path_ratio_vs_shortest"])
            n = len(sel)
            table[fam][method] = {
                "runs": n,
                "success": sum(r["success"] for r in sel),
                "reached": sum(bool(r["reached"]) for r in sel),
                "with_collision": sum(r["collisions"] > 0 for r in sel),
                "collisions": sum(r["collisions"] for r in sel),
                "success_rate": sum(r["success"] for r in sel) / n if n else None,
                "mean_time_to_goal_s": sum(times) / len(times) if times else None,
                "strict": sum(bool(r["success"] and r["strict_reached"]) for r in sel),
                # leader path / lone-vehicle shortest path (companion/core/shortest.py)
                "median_path_vs_shortest": _median(vs),
            }
    return table


def _median(x: list[float]) -> float | None:
    if not x:
        return None
    k = len(x) // 2
    return x[k] if len(x) % 2 else 0.5 * (x[k - 1] + x[k])


def print_table(table: dict[str, dict[str, dict[str, Any]]]) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title="planner families: success = reached and no collision")
    t.add_column("family")
    t.add_column("runs", justify="right")
    for method in METHODS:
        t.add_column(f"{method}: success", justify="right")
        t.add_column("coll.", justify="right")
        t.add_column("mean t", justify="right")
        t.add_column("vs sp", justify="right")
    last = list(table)[-2] if len(table) > 1 else None
    for fam, by in table.items():
        cells = [fam, str(by[METHODS[0]]["runs"])]
        for method in METHODS:
            m = by[method]
            rate = m["success_rate"]
            mean_t = m["mean_time_to_goal_s"]
            cells += [
                f"{m['success']}/{m['runs']} {100 * rate:3.0f}%" if rate is not None else "-",
                str(m["with_collision"]),
                f"{mean_t:.1f} s" if mean_t else "-",
                _fmt(m["median_path_vs_shortest"], 3),
            ]
        t.add_row(*cells, end_section=fam == last)
    Console(width=130).print(t)
    print(
        "coll. = runs with at least one collision; mean t = mean time to goal of reached runs; "
        "vs sp = median leader path / lone-vehicle shortest path"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--jobs", type=int, default=1, help="worker processes (default 1)")
    ap.add_argument("--json", type=Path, default=REPO / "runs" / "planner_families.json")
    ap.add_argument("--reports", type=Path, default=REPO / "runs" / "planner_families")
    ap.add_argument("--all-reports", action="store_true", help="a report folder for every run")
    ap.add_argument("--only", action="append", choices=list(FAMILIES), help="run these families")
    ap.add_argument("--method", action="append", choices=METHODS, help="run these methods")
    ap.add_argument(
        "--max-per-family", type=int, default=None, metavar="K", help="first K scenarios of each"
    )
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=YAML",
        help="override a mission field in every scenario, e.g. gains.gnron='{n: 2, s0_m: 5}'",
    )
    args = ap.parse_args(argv)

    families = args.only or list(FAMILIES)
    methods = args.method or list(METHODS)
    scenarios = [sc for fam in families for sc in list(FAMILIES[fam]())[: args.max_per_family]]
    jobs = [
        (sc, m, str(args.reports), args.all_reports, args.set) for sc in scenarios for m in methods
    ]
    print(f"{len(scenarios)} scenarios x {len(methods)} methods = {len(jobs)} runs", flush=True)
    started = time.perf_counter()
    rows: list[dict[str, Any]] = []
    if args.jobs > 1:
        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            for row in pool.map(run_one, jobs):
                rows.append(row)
                _progress(row)
    else:
        for job in jobs:
            row = run_one(job)
            rows.append(row)
            _progress(row)
    elapsed = time.perf_counter() - started
    table = aggregate(rows)
    print_table(table)
    print(f"{len(rows)} runs in {elapsed:.1f} s wall")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(
        json.dumps(
            {
                "scenarios": [asdict(sc) for sc in scenarios],
                "runs": rows,
                "table": table,
                "overrides": args.set,
                "wall_time_s": elapsed,
            },
            indent=1,
        )
        + "\n"
    )
    print(f"results: {args.json}")
    return 0


def _progress(row: dict[str, Any]) -> None:
    verdict = "ok  " if row["success"] else "FAIL"
    t = row["time_to_goal_s"]
    print(
        f"  {verdict} {row['family']:<10} {row['scenario']:<22} {row['method']:<8} "
        f"reached={row['reached']!s:<5} coll={row['collisions']:<3} "
        f"t={'-' if t is None else f'{t:.1f}'} "
        f"dist={row['final_distance_to_target_m']:.1f} esc={row['escape_activations']} "
        f"slot_clear={_fmt(row['final_slot_clearance_m'])} "
        f"err={_fmt(row['final_tracking_error_m'])} "
        f"path={_fmt(row['path_length_ratio'], 3)} vs_sp={_fmt(row['path_ratio_vs_shortest'], 3)} "
        f"obstructed={','.join(row['obstructed_slots'] or []) or '-'} "
        f"wall={row['wall_time_s']:.2f}s",
        file=sys.stderr,
        flush=True,
    )


def _fmt(x: float | None, digits: int = 1) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


if __name__ == "__main__":
    raise SystemExit(main())
