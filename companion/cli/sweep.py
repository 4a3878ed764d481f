"""`iapf sweep FILE`: Monte Carlo over random ball fields (densities x seeds x escape methods)
and scenario families (companion.report.families) on the ideal model, with FILE's settings, in
a local process pool or on a Dask cluster; a table, sweep.csv, sweep.json and sweep.png."""

from __future__ import annotations

import argparse
import csv
import json
import logging
import math
import os
import re
import sys
import time
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from companion.cli.common import load_or_report, out_dir_problem
from companion.errors import IapfError
from companion.report.families import FAMILIES

if TYPE_CHECKING:
    from distributed import Client

    from companion.report.sweep import Job

MAX_RUNS = 100_000
ESCAPES = ("none", "rotating")
DEFAULT_DENSITIES = (0.02, 0.05)
# the ideal simulator's disturbances (companion/core/disturbance.py), as sim.faults names them
FAULTS = (
    ("wind_m_s", "M/S", "mean wind [m/s]"),
    ("wind_from_deg", "DEG", "where the wind blows from [deg, 270 = west]"),
    ("gust_m_s", "M/S", "gusts, 1 sigma [m/s]"),
    ("pos_drift_m", "M", "drift of the estimates the law sees, 1 sigma [m]"),
)
FAMILY_NAMES = tuple(FAMILIES)
# What --scheduler takes besides "local": a Dask comm address (IPv6 hosts in brackets).
SCHEDULER_ADDRESS = re.compile(r"(?:tcp|tls)://(?:\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(\d{1,5})")
# How long a scheduler gets to answer, and then to have a worker, before we give up on it.
CONNECT_TIMEOUT_S = 10.0


def register(sub: Any) -> None:
    p = sub.add_parser(
        "sweep",
        help="Monte Carlo: fly a mission over many random ball fields and scenario families, "
        "both escape methods",
        description=(
            "Fly FILE in the ideal-model simulator once per (density, seed, escape method), "
            "with a random ball field of that volume density drawn with that seed (the file's "
            "explicit balls kept; the box is the file's obstacles.random region, else the box "
            "around the starts and the target, 15 m wider and 8 m higher and lower), and once "
            "per scenario of each --family and escape method (the family's geometry: starts, "
            "target, balls, slots; FILE's gains, limits without the geofence, escape, "
            "tolerances, sim and graph), in a local process pool or on a Dask cluster "
            "(--scheduler). Prints success rate, collisions, path-ratio and tracking-error "
            "percentiles per family and writes sweep.csv (one row per run), sweep.json and "
            "sweep.png. Exit 0 once every run is done, 1 when a run raised (its density and "
            "seed, or family and scenario, and method named), 2 on bad input or an "
            "unreachable scheduler."
        ),
    )
    p.add_argument("file", type=Path, metavar="FILE", help="mission YAML file")
    p.add_argument(
        "--density",
        type=float,
        nargs="+",
        default=None,
        metavar="D",
        help="volume fractions of the box filled with balls, each in [0, 0.5] "
        "(default: 0.02 0.05 without --family, none with it)",
    )
    p.add_argument(
        "--family",
        action="append",
        default=None,
        metavar="NAME",
        help=f"a scenario family, repeatable: {', '.join(FAMILY_NAMES)}, or all "
        "(docs/simulate.md; its scenarios are fixed: --seeds does not apply)",
    )
    for name, metavar, what in FAULTS:
        p.add_argument(
            f"--{name.replace('_', '-')}",
            type=float,
            default=None,
            metavar=metavar,
            help=f"{what} in every run (sim.faults.{name}; the noise drawn with the run's seed)",
        )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=YAML",
        help="set a mission field in every run, e.g. escape.guide=false or "
        "gains.p_o_m=20, repeatable",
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
        help="worker processes (1: in this process); with --scheduler local, the cluster's "
        "workers; ignored with a scheduler address",
    )
    p.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="run on the Dask scheduler at tcp://HOST:PORT (or tls://), whose workers have "
        "iapf-swarm installed; 'local' starts a Dask cluster of --jobs processes here "
        "(default: a local process pool, no Dask)",
    )
    p.add_argument(
        "--out", type=Path, default=None, metavar="DIR", help="default: runs/<name>-sweep/"
    )
    p.add_argument("--no-plots", action="store_true", help="skip sweep.png")
    p.set_defaults(func=run)


def _densities(args: argparse.Namespace) -> list[float]:
    if args.density is not None:
        return list(args.density)
    return [] if args.family else list(DEFAULT_DENSITIES)


def _families(args: argparse.Namespace) -> list[str]:
    names = args.family or []
    return list(FAMILY_NAMES) if "all" in names else list(dict.fromkeys(names))


def _bad_input(args: argparse.Namespace) -> str | None:
    for name in args.family or []:
        if name not in (*FAMILY_NAMES, "all"):
            return f"--family {name}: expected one of {', '.join(FAMILY_NAMES)} or all"
    for item in args.set:
        key, eq, value = item.partition("=")
        if not eq or not key or any(not part for part in key.split(".")):
            return f"--set {item}: expected KEY=YAML, KEY a dotted mission field"
    if any(not (0.0 <= d <= 0.5) or not math.isfinite(d) for d in _densities(args)):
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
    address = args.scheduler
    if address is not None and address != "local":
        m = SCHEDULER_ADDRESS.fullmatch(address)
        if m is None or not 0 < int(m[1]) < 65536:
            return f"--scheduler {address}: expected tcp://HOST:PORT, tls://HOST:PORT or local"
    n = len(_densities(args)) * args.seeds * len(args.escape or ESCAPES)
    if n > MAX_RUNS:
        return f"{n} runs: expected at most {MAX_RUNS} (fewer densities, seeds or methods)"
    return None


def run(args: argparse.Namespace) -> int:
    from companion.mission import parse_mission
    from companion.mission.yamlread import compose, construct, read_text
    from companion.report.sweep import (
        aggregate,
        apply_overrides,
        default_field,
        family_jobs,
        jobs,
    )

    why = _bad_input(args)
    if why is not None:
        print(f"iapf sweep: {why}", file=sys.stderr)
        return 2
    mission = load_or_report(args.file)
    if mission is None:
        return 2
    doc = construct(compose(read_text(args.file)))  # valid: load_or_report parsed it
    given = [
        f"sim.faults.{name}={getattr(args, name)!r}"
        for name, _, _ in FAULTS
        if getattr(args, name) is not None
    ]
    try:
        doc = apply_overrides(doc, [*given, *args.set])
    except (ValueError, yaml.YAMLError) as exc:
        print(f"iapf sweep: --set: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    points = [v.start_m for v in mission.vehicles] + [mission.target_m]
    field = default_field(doc, points, (args.radius_range[0], args.radius_range[1]))
    densities, families = _densities(args), _families(args)
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    escapes = args.escape or ESCAPES
    todo = jobs(doc, field, densities, seeds, escapes, str(args.file))
    todo += family_jobs(doc, families, escapes, str(args.file), args.first_seed)
    # the first seed of each density and the first scenario of each family must build (a box
    # with no room, or a --set the schema refuses, says so now, not N times)
    from companion.errors import MissionError

    firsts = {job.group: job for job in reversed(todo)}
    for job in reversed(firsts.values()):
        try:
            parse_mission(job.doc, source=str(args.file))
        except MissionError as exc:
            for problem in exc.problems:
                print(f"{args.file} [{job.what}]: {problem}", file=sys.stderr)
            return 2
    out_dir: Path = args.out or Path("runs") / f"{mission.name}-sweep"
    why = out_dir_problem(out_dir)
    if why is not None:
        print(f"iapf sweep: {why}", file=sys.stderr)
        return 2

    err = Console(stderr=True, highlight=False)
    with ExitStack() as stack:
        backend = _open_backend(args.scheduler, args.jobs, stack)
        if isinstance(backend, str):
            print(f"iapf sweep: {backend}", file=sys.stderr)
            return 2
        started = time.perf_counter()
        try:
            rows = _run_all(len(todo), backend.results(todo), err)
        except _RunFailed as exc:
            job = todo[exc.index]
            print(
                f"iapf sweep: the run at {job.what}, escape {job.escape} failed "
                f"{backend.where}: {exc}",
                file=sys.stderr,
            )
            return 1
        wall = time.perf_counter() - started
    table = aggregate(rows)
    cpu = sum(float(r["wall_time_s"] or 0.0) for r in rows)

    # (a file or a pipe gets the whole table, not 80 columns of it)
    out = Console(highlight=False, width=None if sys.stdout.isatty() else 150)
    out.print(family_table(mission.name, table))
    out.print(
        f"{len(rows)} runs in {wall:.1f} s wall {backend.where}; "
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
            "counts": {f"{d:g}": field.count_for(d) for d in densities},
        },
        "scenario_families": families,
        "overrides": [*given, *args.set],
        "jobs": backend.slots,
        "backend": backend.meta,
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


class _RunFailed(IapfError):
    """A run raised instead of returning its row (a bug, or a worker that could not run it)."""

    def __init__(self, index: int, exc: Exception) -> None:
        super().__init__(" ".join(f"{type(exc).__name__}: {exc}".split()))  # one line
        self.index = index


Results = Iterator[tuple[int, dict[str, Any]]]


@dataclass(frozen=True, slots=True)
class Backend:
    """Where the runs go. ``results(todo)`` yields (job index, row) as runs finish and raises
    _RunFailed for a run that raised; ``where`` ends the summary line ("on 2 process(es)"),
    ``meta`` is sweep.json's "backend", ``slots`` the runs that can go at once."""

    results: Callable[[list[Job]], Results]
    where: str
    meta: dict[str, Any]
    slots: int


def _open_backend(scheduler: str | None, n_jobs: int, stack: ExitStack) -> Backend | str:
    """The backend for --scheduler and --jobs, closed with ``stack``; or why there is none."""
    if scheduler is None:
        meta = {"kind": "processes", "jobs": n_jobs}
        where = f"on {n_jobs} process(es)"
        return Backend(lambda todo: _in_pool(todo, n_jobs), where, meta, n_jobs)
    client = _dask_client(scheduler, n_jobs, stack)
    if isinstance(client, str):
        return client
    threads: dict[str, int] = client.nthreads()  # type: ignore[no-untyped-call, unused-ignore]
    n_threads = sum(threads.values())
    meta = {"kind": "dask", "address": scheduler, "workers": len(threads), "threads": n_threads}
    cluster = "a local Dask cluster" if scheduler == "local" else f"the Dask cluster {scheduler}"
    where = f"on {cluster} ({len(threads)} worker{'' if len(threads) == 1 else 's'})"
    return Backend(lambda todo: _on_dask(todo, client), where, meta, n_threads)


def _dask_client(scheduler: str, n_jobs: int, stack: ExitStack) -> Client | str:
    """A client of the scheduler at ``scheduler`` with a worker, or of a new local cluster
    of ``n_jobs`` single-threaded worker processes ("local"); or why there is none. Imported
    here: without --scheduler, Dask is neither needed nor loaded."""
    try:
        from distributed import Client, LocalCluster
    except ImportError as exc:
        return f"--scheduler needs Dask: pip install 'iapf-swarm[dask]' ({exc})"
    # Dask sets its loggers to INFO; here they say only what -v asks for (errors by default)
    level = logging.getLogger().getEffectiveLevel()
    logging.getLogger("distributed").setLevel(logging.ERROR if level >= logging.WARNING else level)
    if scheduler == "local":
        cluster = LocalCluster(  # type: ignore[no-untyped-call, unused-ignore]
            n_workers=n_jobs,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            silence_logs=logging.ERROR,
        )
        stack.enter_context(cluster)
        local: Client = Client(cluster, set_as_default=False)  # type: ignore[no-untyped-call, unused-ignore]
        stack.enter_context(local)
        return local
    why = _not_a_scheduler(scheduler)
    if why is not None:
        return f"--scheduler {scheduler}: {why}"
    try:
        client: Client = Client(scheduler, timeout=CONNECT_TIMEOUT_S, set_as_default=False)  # type: ignore[no-untyped-call, unused-ignore]
    except OSError:  # it shook hands a moment ago, and is gone
        return f"--scheduler {scheduler}: the scheduler stopped answering"
    stack.enter_context(client)
    try:
        client.wait_for_workers(1, timeout=CONNECT_TIMEOUT_S)
    except TimeoutError:
        return (
            f"--scheduler {scheduler}: the scheduler has no worker after "
            f"{CONNECT_TIMEOUT_S:g} s (start some: dask worker {scheduler})"
        )
    return client


def _not_a_scheduler(address: str) -> str | None:
    """Why no Dask scheduler answers at ``address``, or None once one shook hands.

    Probed on a loop of our own before Client is made: a Client whose handshake fails on
    anything but OSError is left half-open and blocks the interpreter's exit for 20 s."""
    import asyncio

    from distributed.comm.core import connect
    from distributed.security import Security

    args = Security().get_connection_args("client")  # type: ignore[no-untyped-call, unused-ignore]
    if address.startswith("tls://") and args["ssl_context"] is None:
        return (
            "tls:// needs Dask's TLS settings (distributed.comm.tls.ca-file, "
            "distributed.comm.tls.client.cert and .key in the Dask config)"
        )

    async def shake_hands() -> None:
        async with asyncio.timeout(CONNECT_TIMEOUT_S):
            comm = await connect(address, timeout=CONNECT_TIMEOUT_S, **args)  # type: ignore[no-untyped-call, unused-ignore]
            await comm.close()

    try:
        asyncio.run(shake_hands())
    except OSError:  # refused, unreachable, closed, or the timeout (TimeoutError)
        return f"no Dask scheduler answered within {CONNECT_TIMEOUT_S:g} s"
    except Exception as exc:  # whatever decoding a stranger's bytes raised
        return f"the peer there is not a Dask scheduler ({type(exc).__name__})"
    return None


def _in_pool(todo: list[Job], n_jobs: int) -> Results:
    """The rows from a local process pool (1: in this process); a failure cancels the
    runs not started yet."""
    from companion.report.sweep import run_one

    if n_jobs == 1:
        for i, job in enumerate(todo):
            try:
                row = run_one(job)
            except Exception as exc:
                raise _RunFailed(i, exc) from exc
            yield i, row
        return
    pool = ProcessPoolExecutor(max_workers=n_jobs)
    try:
        pending: dict[Future[dict[str, Any]], int] = {
            pool.submit(run_one, job): i for i, job in enumerate(todo)
        }
        while pending:
            finished, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in finished:
                i = pending.pop(fut)
                try:
                    row = fut.result()
                except Exception as exc:
                    raise _RunFailed(i, exc) from exc
                yield i, row
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _on_dask(todo: list[Job], client: Client) -> Results:
    """The rows from the Dask cluster behind ``client`` (closing the client on a failure
    releases the rest, and the scheduler drops them)."""
    from distributed import as_completed

    from companion.report.sweep import run_one

    # pure=False: one task per job even if two jobs are equal (a density given twice)
    futures = [client.submit(run_one, job, pure=False) for job in todo]
    index = {fut.key: i for i, fut in enumerate(futures)}
    for fut in as_completed(futures, loop=client.loop):  # type: ignore[no-untyped-call, unused-ignore]
        i = index[fut.key]
        try:
            row = fut.result()
        except Exception as exc:
            raise _RunFailed(i, exc) from exc
        yield i, row


def _run_all(n: int, results: Results, console: Console) -> list[dict[str, Any]]:
    """The ``n`` rows from ``results``, in job order, with a progress bar on a terminal."""
    columns = (
        TextColumn("sweep"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("success {task.fields[ok]}"),
        TimeElapsedColumn(),
    )
    rows: list[dict[str, Any] | None] = [None] * n
    with Progress(*columns, console=console, transient=True,
                  disable=not console.is_terminal) as bar:  # fmt: skip
        task = bar.add_task("sweep", total=n, ok=0)
        ok = 0
        for i, row in results:
            rows[i] = row
            ok += bool(row["success"])
            bar.update(task, advance=1, ok=ok)
    return [r for r in rows if r is not None]


def _fmt(x: float | None, digits: int = 2) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def family_table(name: str, table: list[dict[str, Any]]) -> Table:
    t = Table(title=f"{name}: sweep (success = reached, no collision)", title_justify="left")
    for col, justify in (
        ("family", "left"),
        ("escape", "left"),
        ("runs", "right"),
        ("success", "right"),
        ("strict", "right"),
        ("coll. runs", "right"),
        ("path ratio p50 / p90", "right"),
        ("vs shortest p50 / p90", "right"),
        ("max err p50 / p90 [m]", "right"),
        ("stops", "left"),
    ):
        t.add_column(col, justify=justify)  # type: ignore[arg-type]
    for f in table:
        rate = f["success_rate"]
        t.add_row(
            f["family"],
            f["escape"],
            str(f["runs"]),
            f"{f['success']} ({100 * rate:.0f} %)" if rate is not None else "-",
            str(f["strict_reached"]),
            str(f["runs_with_collision"]),
            f"{_fmt(f['path_ratio_p50'])} / {_fmt(f['path_ratio_p90'])}",
            f"{_fmt(f['path_vs_shortest_p50'])} / {_fmt(f['path_vs_shortest_p90'])}",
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
    """Per family, side by side: the success rate; the reached runs' leader path over the
    lone-vehicle shortest path; every run's worst tracking error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [f"{f['family']}\n{f['escape']}" for f in table]
    width = max(9.0, 1.6 * len(table) + 4.0)
    fig, (a, b, c) = plt.subplots(3, 1, figsize=(width, 9.0), sharex=True)
    a.bar(range(1, len(table) + 1), [100.0 * (f["success_rate"] or 0.0) for f in table])
    a.set_ylim(0.0, 100.0)
    a.set_ylabel("success [%]")

    def per_family(key: str, reached: bool) -> list[list[float]]:
        out = []
        for f in table:
            x = [
                float(r[key])
                for r in rows
                if (r["family"], r["escape"]) == (f["family"], f["escape"])
                and (r["reached"] or not reached)
                and isinstance(r[key], int | float)
                and math.isfinite(r[key])
            ]
            out.append(x or [math.nan])
        return out

    b.boxplot(per_family("path_ratio_vs_shortest", True))
    b.set_ylabel("leader path /\nshortest path")
    c.boxplot(per_family("max_tracking_error_m", False))
    c.set_ylabel("max tracking\nerror [m]")
    c.set_xticks(range(1, len(table) + 1), labels, rotation=90 if len(table) > 8 else 0)
    c.set_xlabel("family / escape")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
