"""`iapf check FILE...`: validate mission files; one line per problem, exit 2 if any."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from companion.errors import MissionError


def register(sub: Any) -> None:
    p = sub.add_parser(
        "check",
        help="validate mission files",
        description=(
            "Validate mission YAML files against the schema (docs/missions.md). Prints "
            "'FILE: ok (...)' per good file and one 'FILE: field.path: expected ...' line per "
            "problem to stderr; exit 0 when every file is good, 2 otherwise. A 'FILE: warning: "
            "...' line (exit status unchanged) says when a mission is larger than the stack "
            "flies in real time (README, Performance)."
        ),
    )
    p.add_argument("files", nargs="+", type=Path, metavar="FILE", help="mission YAML file(s)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from companion.mission import load_mission

    status = 0
    for path in args.files:
        try:
            mission = load_mission(path)
        except MissionError as exc:
            status = 2
            for problem in exc.problems:
                print(f"{path}: {problem}", file=sys.stderr)
            continue
        print(f"{path}: ok ({len(mission.vehicles)} vehicles, {len(mission.balls)} obstacles)")
        for warning in realtime_warnings(len(mission.vehicles)):
            print(f"{path}: warning: {warning}", file=sys.stderr)
    return status


# Largest swarms measured to fly in real time with `iapf run` on a 2-core machine (README,
# Performance; docs/companion.md): the broker saturates first, under N x (N - 1) x 10 state
# deliveries per second with the complete graph.
REALTIME_VEHICLES_EMBEDDED = 14  # the embedded amqtt broker
REALTIME_VEHICLES_MOSQUITTO = 20


def realtime_warnings(n_vehicles: int) -> list[str]:
    """What a mission of ``n_vehicles`` should know before it is flown on one machine."""
    if n_vehicles > REALTIME_VEHICLES_MOSQUITTO:
        return [
            f"{n_vehicles} vehicles: above the {REALTIME_VEHICLES_MOSQUITTO} that fly in real "
            f"time with mosquitto on one 2-core machine (README, Performance); expect the "
            f"formation to degrade unless the companions run on several computers"
        ]
    if n_vehicles > REALTIME_VEHICLES_EMBEDDED:
        return [
            f"{n_vehicles} vehicles: above the {REALTIME_VEHICLES_EMBEDDED} that the embedded "
            f"broker of `iapf run` serves in real time; use --broker with mosquitto "
            f"(up to {REALTIME_VEHICLES_MOSQUITTO})"
        ]
    return []
