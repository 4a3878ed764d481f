"""`iapf run FILE`: the whole stack on this machine: broker, emulator, one companion per vehicle."""

from __future__ import annotations

import argparse
import asyncio
import sys
from pathlib import Path

from companion.errors import MissionError, UsageError


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "run",
        help="fly a mission end to end on the emulator: broker + sim_bridge + N companions",
        description=(
            "Start a broker (embedded amqtt unless --broker), the sim_bridge emulator with the "
            "mission's vehicles and one companion process per vehicle; show live progress; write "
            "the run folder (summary.json as `iapf simulate`, plots, per-vehicle logs). Exit 0 "
            "when the mission succeeded, 1 when not, 2 on bad input, 130 when interrupted."
        ),
    )
    p.add_argument("file", type=Path, metavar="FILE", help="mission YAML file")
    p.add_argument("--speedup", type=float, default=1.0, help="simulated time / wall time")
    p.add_argument("--broker", default=None, help="use this broker (mqtt://HOST:PORT)")
    p.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4")
    p.add_argument("--escape", choices=("none", "rotating"), default=None)
    p.add_argument("--link", choices=("pymavlink", "mavsdk"), default="pymavlink")
    p.add_argument("--rate", type=float, default=25.0, help="companion control rate [Hz]")
    p.add_argument("--state-rate", type=float, default=10.0, help="companion state messages [Hz]")
    p.add_argument("--out", type=Path, default=None, metavar="DIR", help="run folder")
    p.add_argument("--base-port", type=int, default=None, help="first emulator UDP port")
    p.add_argument(
        "--gcs-port", type=int, default=None, help="emulator also streams to 127.0.0.1:PORT (QGC)"
    )
    p.add_argument(
        "--keep-autopilot-limits",
        action="store_true",
        help="do not configure the emulated autopilots' speed/acceleration limits for the mission",
    )
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--timeout", type=float, default=None, help="give up after this many wall s")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from companion.mission import load_mission

    try:
        mission = load_mission(args.file)
    except MissionError as exc:
        for problem in exc.problems:
            print(f"{args.file}: {problem}", file=sys.stderr)
        return 2
    if args.link == "mavsdk" and args.autopilot != "px4":
        print("iapf run: --link mavsdk drives PX4 only (use --autopilot px4)", file=sys.stderr)
        return 2
    if not 0.1 <= args.speedup <= 50:
        print(f"iapf run: --speedup {args.speedup:g}: expected 0.1..50", file=sys.stderr)
        return 2
    try:
        from companion.swarm.bus import parse_broker_url

        if args.broker is not None:
            parse_broker_url(args.broker)
        from companion.fly.supervisor import RunOptions, Supervisor

        escape = args.escape or mission.escape.method
        out = args.out or Path("runs") / f"{mission.name}-run-{escape}"
        opts = RunOptions(
            mission_path=args.file,
            out_dir=out,
            speedup=args.speedup,
            broker=args.broker,
            autopilot=args.autopilot,
            escape=escape,
            link=args.link,
            rate_hz=args.rate,
            state_hz=args.state_rate,
            base_port=args.base_port,
            plots=not args.no_plots,
            timeout_s=args.timeout,
            gcs_port=args.gcs_port,
            raise_limits=not args.keep_autopilot_limits,
        )
        return asyncio.run(Supervisor(mission, opts).run())
    except UsageError as exc:
        print(f"iapf run: {exc}", file=sys.stderr)
        return 2
