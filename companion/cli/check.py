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
            "problem to stderr; exit 0 when every file is good, 2 otherwise."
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
    return status
