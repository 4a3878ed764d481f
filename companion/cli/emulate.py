"""`iapf emulate`: hands over to the sim_bridge emulator (`python -m sim_bridge`).

companion never imports sim_bridge; they meet on the wire only, so this subcommand replaces
the current process with the emulator's own command line.
"""

from __future__ import annotations

import argparse
import os
import sys

PROG_ENV = "SIM_BRIDGE_PROG"  # = sim_bridge.config.PROG_ENV (no import: they meet on the wire)


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = sub.add_parser(
        "emulate",
        help="run the MAVLink point-mass emulator (PX4 or ArduCopter personality)",
        add_help=False,
        prefix_chars="\0",  # pass every argument, --help included, to the emulator
    )
    parser.add_argument("args", nargs=argparse.REMAINDER)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    argv = [sys.executable, "-m", "sim_bridge", *args.args]
    sys.stdout.flush()
    sys.stderr.flush()
    env = {**os.environ, PROG_ENV: "iapf emulate"}  # its usage and errors name this command
    os.execve(sys.executable, argv, env)
    return 0  # not reached
