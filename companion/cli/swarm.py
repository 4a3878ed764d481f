"""`iapf swarm hold|resume|land|rtl|abort`: send a swarm command over the bus."""

from __future__ import annotations

import argparse
import asyncio
import sys
from pathlib import Path
from typing import get_args

from companion.errors import PeerError, UsageError
from companion.security.config import add_broker_options, broker_options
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
    p.add_argument("--broker", required=True, metavar="URL",
                   help="swarm broker, mqtt://HOST:PORT or mqtts://[USER@]HOST:PORT")  # fmt: skip
    add_broker_options(p)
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
    sec = p.add_argument_group("swarm security (docs/security.md): commands are signed")
    sec.add_argument("--keys", type=Path, default=None, metavar="DIR",
                     help="key folder: DIR/operator.key and DIR/swarm.keys (`iapf run` writes "
                     "one in its run folder: RUN/keys)")  # fmt: skip
    sec.add_argument("--key", type=Path, default=None, metavar="FILE", help="the operator key")
    sec.add_argument("--swarm-keys", type=Path, default=None, metavar="FILE",
                     help="public keys by id (checks that --key is the operator's)")  # fmt: skip
    sec.add_argument("--insecure", action="store_true",
                     help="send it unsigned (a signed swarm ignores it)")  # fmt: skip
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
    from companion.security.config import bus_auth, resolve
    from companion.security.keys import OPERATOR

    name = mission_name(args.mission)
    if name is None:
        return 2
    try:
        broker = broker_options(args).parse(args.broker)
        auth = bus_auth(
            resolve(args.keys, args.key, args.swarm_keys, OPERATOR, args.insecure), OPERATOR, ()
        )
        signer = None if auth is None else auth.signer
        cmd = operator_command(args.command, args.vehicle, signed=signer is not None)
        asyncio.run(send_command(broker, name, cmd, signer=signer, timeout_s=args.timeout))
    except (UsageError, PeerError) as exc:
        print(f"iapf swarm: {exc}", file=sys.stderr)
        return 2
    who = args.vehicle or "every vehicle"
    print(f"{args.command} sent to {who} of {name} via {broker}")
    return 0
