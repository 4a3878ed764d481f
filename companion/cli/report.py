"""`iapf report RUN_DIR`: summary.json and plots from the companions' logs of a run or a field flight."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from companion.cli.common import load_or_report

RUN_RECORD = "run.json"  # = companion.fly.supervisor.RUN_RECORD (written by `iapf run`)
MISSION_COPY = "mission.yaml"  # = companion.fly.supervisor.MISSION_COPY
TRUTH = "truth.npz"  # = companion.fly.supervisor.TRUTH (the emulator's true positions)


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "report",
        help="build summary.json and the plots from the companions' logs in a run folder",
        description=(
            "Merge RUN_DIR/vehicles/<id>/samples.npz (what each `iapf companion --log` wrote) "
            "onto one time grid from the leader's go phase and write summary.json, "
            "trajectory.npz/.csv and the plots into RUN_DIR, as `iapf run` does at its end. "
            "The mission is --mission FILE, else the copy `iapf run` left in RUN_DIR "
            "(mission.yaml), else the path recorded in RUN_DIR/run.json. Exit 0 when the "
            "target was reached with no collision and every companion ended in success, 1 "
            "when not (or no vehicle reached the go phase), 2 on bad input."
        ),
    )
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="the run folder")
    p.add_argument(
        "--mission",
        type=Path,
        default=None,
        metavar="FILE",
        help="mission YAML file (default: RUN_DIR/mission.yaml, else the one in run.json)",
    )
    p.add_argument(
        "--escape",
        choices=("none", "rotating"),
        default=None,
        help="escape method flown (default: the recorded one, else the mission's)",
    )
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots (faster)")
    p.set_defaults(func=run)


def _record(run_dir: Path) -> dict[str, Any]:
    path = run_dir / RUN_RECORD
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def mission_file(run_dir: Path, given: Path | None, record: dict[str, Any]) -> Path | None:
    """Which mission file to use: the option, the copy in the run folder, the recorded path."""
    if given is not None:
        return given
    if (run_dir / MISSION_COPY).is_file():
        return run_dir / MISSION_COPY
    recorded = record.get("mission")
    return Path(recorded) if isinstance(recorded, str) else None


def run(args: argparse.Namespace) -> int:
    from companion.cli.simulate import succeeded, summary_table
    from companion.fly.merge import companion_outcome, flight_stats, merge_logs
    from companion.fly.verdict import swarm_verdict
    from companion.report.writer import truth_summary, write_report

    run_dir: Path = args.run_dir
    if not run_dir.is_dir():
        print(f"iapf report: {run_dir}: not a folder", file=sys.stderr)
        return 2
    record = _record(run_dir)
    path = mission_file(run_dir, args.mission, record)
    if path is None:
        print(
            f"iapf report: {run_dir}: no mission recorded (no {MISSION_COPY} or {RUN_RECORD}); "
            "give --mission FILE",
            file=sys.stderr,
        )
        return 2
    mission = load_or_report(path)
    if mission is None:
        return 2
    escape = args.escape or record.get("escape") or mission.escape.method
    mission = mission.with_escape(escape)
    vdirs = {vid: run_dir / "vehicles" / vid for vid in mission.vehicle_ids}
    from companion.fly.log import has_samples

    missing = [vid for vid, d in vdirs.items() if not has_samples(d)]
    if len(missing) == len(vdirs):
        print(
            f"iapf report: {run_dir}/vehicles/<id>/samples.npz: none found for "
            f"{', '.join(mission.vehicle_ids)}",
            file=sys.stderr,
        )
        return 1
    outcomes = {vid: companion_outcome(d) for vid, d in vdirs.items()}
    traj = merge_logs(mission, vdirs)
    if traj is None:
        print(f"iapf report: {run_dir}: the leader never reached the go phase", file=sys.stderr)
        return 1
    speedup = float(record.get("speedup") or 1.0)
    duration_s = float(traj.t_s[-1]) if traj.n_samples else 0.0
    extra = {k: record[k] for k in ("sim", "autopilot", "link", "speedup") if k in record}
    summary = write_report(
        run_dir,
        mission,
        traj,
        wall_time_s=duration_s / speedup,
        plots=not args.no_plots,
        producer="iapf report",
        mission_file=str(path),
        companion_outcome=outcomes,
        missing_vehicle_logs=missing,
        **flight_stats(mission, vdirs),
        **swarm_verdict(mission, vdirs, traj),
        **truth_summary(mission, run_dir / TRUTH),
        **extra,
    )
    from rich.console import Console

    console = Console(highlight=False)
    console.print(summary_table(summary))
    for vid, outcome in outcomes.items():
        if outcome != "success":
            console.print(f"[red]{vid}: companion outcome {outcome or 'unknown (no end event)'}[/]")
    ok = succeeded(summary) and all(o == "success" for o in outcomes.values())
    verdict = "[bold green]success[/]" if ok else "[bold red]FAILED[/]"
    console.print(f"{verdict}; report in {run_dir}/", soft_wrap=True)
    return 0 if ok else 1
