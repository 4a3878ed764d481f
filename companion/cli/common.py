"""What several subcommands share: loading a mission file with its problems reported."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TYPE_CHECKING

from companion.errors import MissionError

if TYPE_CHECKING:
    from companion.mission import Mission


def load_or_report(path: Path) -> Mission | None:
    """The mission in ``path``, or None after one line per problem on stderr (exit 2 then)."""
    from companion.mission import load_mission

    try:
        return load_mission(path)
    except MissionError as exc:
        for problem in exc.problems:
            print(f"{path}: {problem}", file=sys.stderr)
        return None
