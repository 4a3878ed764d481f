"""Shared by the subcommands: mission loading with its problems reported, --out, the help."""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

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


class HelpFormatter(argparse.HelpFormatter):
    """Every option's help ends with its default, unless the help already names it.

    Flags (store_true) and options whose default is None say what happens without them in
    their own words, so nothing is appended for them.
    """

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        if (
            not action.option_strings
            or default is None
            or default is False
            or default is argparse.SUPPRESS
            or "default" in text
        ):
            return text
        return f"{text} (default: %(default)s)" if text else "default: %(default)s"


class Parser(argparse.ArgumentParser):
    """The parser of every subcommand: defaults shown in the help (HelpFormatter)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)


def out_dir_problem(path: Path) -> str | None:
    """Why ``path`` cannot be a report/run folder, or None once it exists and takes files.

    Called before any work, so a long run never ends in a traceback over its output folder.
    """
    if path.exists() and not path.is_dir():
        return f"--out {path}: exists and is not a folder"
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        return f"--out {path}: cannot write there ({exc.strerror or exc})"
    return None


def add_companion_options(p: argparse.ArgumentParser) -> None:
    """The options `iapf run` and `iapf fly` hand to every companion they start."""
    p.add_argument(
        "--escape",
        choices=("none", "rotating"),
        default=None,
        help="local-minimum escape: none = traditional APF, rotating = IAPF (default: the file's)",
    )
    p.add_argument(
        "--link",
        choices=("pymavlink", "mavsdk"),
        default="pymavlink",
        help="the companions' MAVLink backend (mavsdk: PX4 only)",
    )
    p.add_argument("--rate", type=float, default=25.0, help="companion control rate [Hz]")
    p.add_argument(
        "--state-rate", type=float, default=10.0, help="companion state messages on the bus [Hz]"
    )
