"""`iapf preflight MISSION --fleet FLEET`: check every autopilot against the mission; never arms."""

from __future__ import annotations

import argparse
import asyncio
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

from companion.cli.common import load_or_report
from companion.errors import MissionError, UsageError

if TYPE_CHECKING:
    from companion.fly.preflight import Check, Probe, Thresholds
    from companion.mission import Mission

ITEMS = ("autopilot", "gps", "ekf", "battery", "home", "limits", "fence", "signing", "clock",
         "link")  # fmt: skip
_STYLE = {"ok": "green", "warn": "yellow", "fail": "bold red"}


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "preflight",
        help="check every vehicle's autopilot against the mission before flying (never arms)",
        description=(
            "Connect to each vehicle of MISSION (the FLEET file's links, or one --connect URL "
            "--vehicle ID), ask for and listen to what its autopilot reports, and print one row "
            "per vehicle: autopilot and firmware, GPS fix and satellites, EKF, battery, home "
            "against the vehicle's start_m, speed/acceleration limits against the mission's, "
            "geofence, MAVLink signing, clock offset, link round trip and loss. Never arms or "
            "changes anything. Exit 0 when every vehicle passes, 1 when one fails (its row says "
            "why), 2 on bad input."
        ),
    )
    p.add_argument("file", type=Path, metavar="MISSION", help="mission YAML file")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--fleet", type=Path, metavar="FILE", help="fleet YAML file (iapf fly's)")
    src.add_argument("--connect", metavar="URL", help="one autopilot link (with --vehicle)")
    p.add_argument("--vehicle", metavar="ID", default=None, help="the vehicle at --connect")
    add_preflight_options(p)
    p.set_defaults(func=run)


def add_preflight_options(p: argparse.ArgumentParser) -> None:
    """The options `iapf preflight` and `iapf fly` (which runs it first) share."""
    g = p.add_argument_group("preflight")
    g.add_argument(
        "--signing-key",
        type=Path,
        default=None,
        metavar="FILE",
        help="MAVLink 2 signing key: sign, and fail a vehicle whose frames are unsigned "
        "(default: none, unsigned)",
    )
    g.add_argument(
        "--connect-timeout",
        type=float,
        default=30.0,
        metavar="S",
        help="wait this long for each autopilot's HEARTBEAT and position [s]",
    )
    g.add_argument(
        "--sample", type=float, default=3.0, metavar="S",
        help="listen this long for GPS, EKF, battery and link loss [s]",
    )  # fmt: skip
    g.add_argument("--min-battery", type=float, default=50.0, metavar="PCT",
                   help="fail below this remaining charge [%%]")  # fmt: skip
    g.add_argument("--min-satellites", type=int, default=6, metavar="N",
                   help="fail below this many GPS satellites (PX4 EKF2_REQ_NSATS)")  # fmt: skip


def preflight_defaults(**given: object) -> argparse.Namespace:
    """The preflight options at their defaults, with ``given`` on top (for `iapf fly`)."""
    p = argparse.ArgumentParser(add_help=False)
    add_preflight_options(p)
    ns = p.parse_args([])
    for name, value in given.items():
        setattr(ns, name, value)
    return ns


def thresholds_from(args: argparse.Namespace) -> Thresholds:
    from companion.fly.preflight import Thresholds

    return Thresholds(min_satellites=args.min_satellites, min_battery_pct=args.min_battery)


def run(args: argparse.Namespace) -> int:
    mission = load_or_report(args.file)
    if mission is None:
        return 2
    if args.connect is not None:
        if args.vehicle is None:
            print("iapf preflight: --connect needs --vehicle ID", file=sys.stderr)
            return 2
        if args.vehicle not in mission.vehicle_ids:
            print(
                f"iapf preflight: --vehicle {args.vehicle!r}: not in mission {mission.name} "
                f"(expected one of {', '.join(mission.vehicle_ids)})",
                file=sys.stderr,
            )
            return 2
        targets, expected = {args.vehicle: args.connect}, {}
    else:
        from companion.fly.fleet import load_fleet

        try:
            fleet = load_fleet(args.fleet, mission)
        except MissionError as exc:
            for problem in exc.problems:
                print(f"{args.fleet}: {problem}", file=sys.stderr)
            return 2
        targets = {vid: v.connect for vid, v in fleet.vehicles.items()}
        expected = {vid: v.autopilot for vid, v in fleet.vehicles.items() if v.autopilot}
    try:
        ok = check_fleet(mission, targets, expected, args)
    except UsageError as exc:
        print(f"iapf preflight: {exc}", file=sys.stderr)
        return 2
    return 0 if ok else 1


def check_fleet(
    mission: Mission,
    targets: Mapping[str, str],
    expected: Mapping[str, str],
    args: argparse.Namespace,
) -> bool:
    """Probe every vehicle at once, print the table; True when every vehicle passes.
    UsageError for bad options (a bad URL, an unreadable key)."""
    from companion.fly.preflight import evaluate, passed, probe_all
    from companion.mavlink.signing import load_key
    from companion.mavlink.url import parse_link_url

    for vid, url in targets.items():
        try:
            parse_link_url(url)
        except UsageError as exc:
            raise UsageError(f"vehicle {vid}: {exc}") from None
    for name in ("connect_timeout", "sample"):
        value = getattr(args, name)
        if not 0 < value <= 600:
            raise UsageError(f"--{name.replace('_', '-')} {value}: expected 0 < S <= 600 s")
    key = load_key(args.signing_key) if args.signing_key is not None else None
    budget = args.connect_timeout + args.sample + 15.0  # + the parameter reads, bounded
    probes = asyncio.run(
        probe_all(dict(targets), budget_s=budget, connect_timeout_s=args.connect_timeout,
                  sample_s=args.sample, signing_key=key)
    )  # fmt: skip
    th = thresholds_from(args)
    results = {
        vid: evaluate(p, mission, expected_autopilot=expected.get(vid), thresholds=th)
        for vid, p in probes.items()
    }
    print_table(mission, probes, results)
    return all(passed(checks) for checks in results.values())


def print_table(
    mission: Mission, probes: dict[str, Probe], results: dict[str, list[Check]]
) -> None:
    from rich.console import Console
    from rich.table import Table

    from companion.fly.preflight import passed

    table = Table(title=f"preflight: {mission.name}", show_lines=True)
    table.add_column("vehicle")
    for item in ITEMS:
        table.add_column(item)
    table.add_column("verdict")
    for vid, checks in results.items():
        by_item = {c.item: c for c in checks}
        cells = []
        for item in ITEMS:
            c = by_item.get(item)
            cells.append("" if c is None else f"[{_STYLE[c.level]}]{c.value}[/]")
        bad = [c for c in checks if c.level == "fail"]
        verdict = (
            "[green]PASS[/]"
            if passed(checks)
            else "[bold red]FAIL[/]: " + "; ".join(f"{c.item}: {c.why}" for c in bad)
        )
        table.add_row(vid, *cells, verdict)
    console = Console(width=max(160, Console().width))
    console.print(table)
    for vid, cs in results.items():
        for c in cs:  # one line each, whole: the table may wrap its cells
            if c.level != "ok":
                word = "[bold red]FAIL[/]" if c.level == "fail" else "[yellow]warning[/]"
                console.print(f"{word} {vid} {c.item}: {c.why} ({c.value})", soft_wrap=True)
    n_ok = sum(passed(cs) for cs in results.values())
    console.print(f"{n_ok} of {len(results)} vehicles pass")
