"""`iapf monitor --broker URL --mission FILE`: live view, keys and report from the bus alone."""

from __future__ import annotations

import argparse
import asyncio
import sys
from pathlib import Path

from companion.cli.common import load_or_report, out_dir_problem
from companion.errors import UsageError


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "monitor",
        help="watch a swarm flying elsewhere: live view, keys and report from the bus alone",
        description=(
            "Subscribe to the states and statuses of MISSION's vehicles on the broker (their "
            "companions run elsewhere, e.g. on the vehicles), show `iapf run`'s live view with "
            "its keys (h hold, c resume, l land, r rtl), and when every companion has exited, "
            "Ctrl-C or --timeout, write the run folder's report from what the bus carried. "
            "Exit 0 success, 1 the mission did not succeed, 2 bad input, 130 interrupted."
        ),
    )
    p.add_argument("--broker", required=True, metavar="URL", help="swarm broker, mqtt://HOST:PORT")
    p.add_argument("--mission", required=True, type=Path, metavar="FILE", help="mission YAML file")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="DIR",
        help="run folder (default: runs/<mission>-monitor/)",
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=None,
        metavar="S",
        help="stop watching after this many wall s [s] (default: 300 + t_max_s)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from companion.fly.monitor import Monitor
    from companion.swarm.bus import parse_broker_url

    mission = load_or_report(args.mission)
    if mission is None:
        return 2
    out: Path = args.out or Path("runs") / f"{mission.name}-monitor"
    try:
        parse_broker_url(args.broker)
    except UsageError as exc:
        print(f"iapf monitor: {exc}", file=sys.stderr)
        return 2
    why = out_dir_problem(out)
    if why is not None:
        print(f"iapf monitor: {why}", file=sys.stderr)
        return 2
    timeout = args.timeout if args.timeout is not None else 300.0 + mission.sim.t_max_s
    return asyncio.run(Monitor(mission, args.broker, out, timeout).run())
