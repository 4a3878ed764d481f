"""The `iapf` command line: one subcommand per module of this package.

Each subcommand module exposes ``register(subparsers)``, which adds its parser and sets
``func`` to a callable taking the parsed namespace and returning the exit status:
0 success, 1 the mission did not succeed, 2 bad input (file, field, peer), 130 interrupted.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from companion import __version__
from companion.cli.common import Parser

# Module names under companion.cli, in the order `iapf --help` lists them.
SUBCOMMANDS = (
    "check", "simulate", "emulate", "companion", "run", "preflight", "fly", "monitor", "swarm", "homes",
    "report", "signing_key", "security", "sweep",
)  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="iapf",
        description="Fly multi-UAV formations with the Improved Artificial Potential Field method.",
    )
    parser.add_argument("--version", action="version", version=f"iapf-swarm {__version__}")
    parser.add_argument(
        "-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    for name in SUBCOMMANDS:
        try:
            module = importlib.import_module(f"companion.cli.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"companion.cli.{name}":
                raise
            continue  # subcommand not built yet
        module.register(sub)
    show_defaults(parser)
    return parser


def show_defaults(parser: argparse.ArgumentParser) -> None:
    """Every option that takes a value says its default in its help (as
    ArgumentDefaultsHelpFormatter does, but once, and "none" rather than "None")."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                show_defaults(child)
            continue
        if not action.option_strings or action.nargs == 0 or action.required:
            continue
        if action.help in (None, argparse.SUPPRESS) or "default" in action.help:
            continue
        shown = "none" if action.default is None else "%(default)s"
        action.help = f"{action.help} (default: {shown})"


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help(sys.stderr)
        return 2
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args))
    except KeyboardInterrupt:
        return 130
