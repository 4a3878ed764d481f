"""`iapf simulate FILE`: fly a mission in the ideal-model simulator and write its report folder."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from companion.cli.common import load_or_report, out_dir_problem

if TYPE_CHECKING:
    from companion.mission import Mission
    from companion.report.simrun import SimRun

EscapeMethod = Literal["none", "rotating"]


def register(sub: Any) -> None:
    p = sub.add_parser(
        "simulate",
        help="fly a mission in the ideal-model simulator, write summary, data and plots",
        description=(
            "Simulate the mission with the paper's ideal model (q'' = u) for the whole swarm and "
            "write summary.json, trajectory.npz/.csv and PNG plots. Exit 0 when the leader "
            "reached the target with the formation in place and no collision, 1 otherwise, "
            "2 on a bad mission file."
        ),
    )
    p.add_argument("file", type=Path, metavar="FILE", help="mission YAML file")
    p.add_argument(
        "--escape",
        choices=("none", "rotating"),
        default=None,
        help="local-minimum escape: none = traditional APF, rotating = IAPF (default: the file's)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="DIR",
        help="report folder (default: runs/<mission name>-<escape>/)",
    )
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots (faster)")
    p.set_defaults(func=run)


def succeeded(summary: dict[str, Any]) -> bool:
    """What exit status 0 means: target reached, formation in place, nothing hit (in the go
    phase, and in every phase when the companions' logs say: ``collisions_all_phases``; and
    in truth when the emulator recorded it: ``truth``)."""
    truth = summary.get("truth") or {}
    return (
        bool(summary["reached"])
        and int(summary["collisions"]) == 0
        and int(summary.get("collisions_all_phases", 0)) == 0
        and int(truth.get("collisions", 0)) == 0
    )


def run(args: argparse.Namespace) -> int:
    from companion.report.writer import write_report

    mission = load_or_report(args.file)
    if mission is None:
        return 2
    escape: EscapeMethod = args.escape or mission.escape.method
    out_dir: Path = args.out or Path("runs") / f"{mission.name}-{escape}"
    why = out_dir_problem(out_dir)
    if why is not None:
        print(f"iapf simulate: {why}", file=sys.stderr)
        return 2

    console = Console(highlight=False)
    run_ = _simulate_with_progress(mission, escape, Console(stderr=True, highlight=False))
    summary = write_report(
        out_dir,
        run_.mission,
        run_.trajectory,
        wall_time_s=run_.wall_time_s,
        plots=not args.no_plots,
        **run_.report_fields(),
    )
    console.print(summary_table(summary))
    ok = succeeded(summary)
    verdict = "[bold green]success[/]" if ok else "[bold red]FAILED[/]"
    console.print(f"{verdict}; report in {out_dir}/", soft_wrap=True)
    return 0 if ok else 1


def _simulate_with_progress(mission: Mission, escape: EscapeMethod, console: Console) -> SimRun:
    """The simulation, with a progress bar over t_max_s on a terminal (nothing otherwise)."""
    from companion.report.simrun import run_simulation

    columns = (
        TextColumn("simulating {task.description}"),
        BarColumn(),
        TextColumn("t = {task.completed:6.1f} / {task.total:.0f} s (simulated)"),
        TextColumn("leader to target {task.fields[dist]:6.1f} m"),
        TimeElapsedColumn(),
    )
    with Progress(*columns, console=console, transient=True,
                  disable=not console.is_terminal) as bar:  # fmt: skip
        task = bar.add_task(mission.name, total=mission.sim.t_max_s, dist=float("nan"))

        def on_sample(t_s: float, dist_m: float) -> None:
            bar.update(task, completed=t_s, dist=dist_m)

        return run_simulation(mission, escape, progress=on_sample)


def _num(value: Any, unit: str, digits: int = 2) -> str:
    if value is None:
        return "-"
    return f"{value:.{digits}f} {unit}".rstrip()


def summary_table(summary: dict[str, Any]) -> Table:
    verdict = "[bold green]reached[/]" if summary["reached"] else "[bold red]NOT reached[/]"
    table = Table(
        title=f"{summary['mission']}  (escape: {summary['escape_method']})",
        show_header=False,
        title_justify="left",
    )
    table.add_column("metric", style="cyan")
    table.add_column("value", justify="right")
    ratio = summary.get("path_length_ratio")
    rows = [
        ("target", verdict),
        ("stopped because", str(summary.get("stop_reason", "-"))),
        ("time to goal", _num(summary["time_to_goal_s"], "s", 1)),
        (
            "leader path",
            _num(summary["path_length_m"], "m", 1) + (f"  (x{ratio:.3f})" if ratio else ""),
        ),
        ("final distance to target", _num(summary["final_distance_to_target_m"], "m")),
        ("min separation", _num(summary["min_separation_m"], "m")),
        ("min obstacle clearance", _num(summary["min_clearance_m"], "m")),
        (
            "collisions",
            f"[{'red' if summary['collisions'] else 'green'}]{summary['collisions']}[/]",
        ),
        (
            "tracking error max / final",
            f"{_num(summary['max_tracking_error_m'], '')} / "
            f"{_num(summary['final_tracking_error_m'], 'm')}",
        ),
        (
            "escape activations",
            f"{summary['escape_activations']} ({_num(summary['escape_duration_s'], 's', 1)})",
        ),
        ("simulated time", _num(summary["sim_time_s"], "s", 1)),
        ("wall time", _num(summary["wall_time_s"], "s")),
    ]
    for name, value in rows:
        table.add_row(name, value)
    return table
