"""`iapf swarm hold|resume|land|rtl|abort`: send a swarm command over the bus."""

from __future__ import annotations

import argparse
import asyncio
import sys
from pathlib import Path
from typing import get_args

from companion.errors import PeerError, UsageError
from companion.swarm.codec import Command


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "swarm",
        help="send a swarm command (hold, resume, land, rtl, abort) to every vehicle or one",
        description=(
            "Publish a swarm command on iapf/<mission>/cmd (QoS 1, not retained). hold: each "
            "flying vehicle switches to the autopilot's hold (PX4 AUTO.LOITER, ArduCopter "
            "BRAKE) and waits; resume: paused vehicles go back to offboard and to the phase they "
            "left; land: land where they are; rtl: the autopilot's return to launch; abort: "
            "land, and on the ground stay there. Exit 0 once the broker has the command, "
            "2 on bad input or an unreachable broker."
        ),
    )
    p.add_argument("command", choices=get_args(Command), metavar="COMMAND",
                   help="hold | resume | land | rtl | abort")  # fmt: skip
    p.add_argument("--broker", required=True, metavar="URL", help="swarm broker, mqtt://HOST:PORT")
    p.add_argument(
        "--mission",
        required=True,
        metavar="NAME",
        help="the mission's name (its topics iapf/NAME/...), or its YAML file",
    )
    p.add_argument(
        "--vehicle",
        default=None,
        metavar="ID",
        help="only this vehicle (default: every vehicle of the mission)",
    )
    p.add_argument("--timeout", type=float, default=5.0, help="wait this long for the broker [s]")
    p.set_defaults(func=run)


def mission_name(text: str) -> str | None:
    """The mission name ``text`` names: itself, or the ``name`` of the YAML file it is."""
    path = Path(text)
    if text.endswith((".yaml", ".yml")) or path.is_file():
        from companion.cli.common import load_or_report

        mission = load_or_report(path)
        return None if mission is None else mission.name
    return text


def run(args: argparse.Namespace) -> int:
    from companion.fly.operator import operator_command, send_command
    from companion.swarm.bus import parse_broker_url

    name = mission_name(args.mission)
    if name is None:
        return 2
    try:
        broker = parse_broker_url(args.broker)
        cmd = operator_command(args.command, args.vehicle)
        asyncio.run(send_command(broker, name, cmd, timeout_s=args.timeout))
    except (UsageError, PeerError) as exc:
        print(f"iapf swarm: {exc}", file=sys.stderr)
        return 2
    who = args.vehicle or "every vehicle"
    print(f"{args.command} sent to {who} of {name} via {broker}")
    return 0
