"""`iapf monitor --broker URL --mission FILE`: live view, keys and report from the bus alone."""

from __future__ import annotations

import argparse
import asyncio
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from companion.cli.common import load_or_report, out_dir_problem
from companion.errors import UsageError
from companion.security.config import add_broker_options, broker_options

if TYPE_CHECKING:
    from companion.mission import Mission
    from companion.security.envelope import BusAuth, Signer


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
    p.add_argument("--broker", required=True, metavar="URL",
                   help="swarm broker, mqtt://HOST:PORT or mqtts://[USER@]HOST:PORT")  # fmt: skip
    add_broker_options(p)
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
    sec = p.add_argument_group(
        "swarm security (docs/security.md): the keys' commands are signed with the operator key"
    )
    sec.add_argument("--keys", type=Path, default=None, metavar="DIR",
                     help="key folder: DIR/operator.key signs the commands, DIR/swarm.keys "
                     "checks what is shown (`iapf run` writes one: RUN/keys)")  # fmt: skip
    sec.add_argument("--operator-key", type=Path, default=None, metavar="FILE",
                     help="the operator key (instead of DIR/operator.key)")  # fmt: skip
    sec.add_argument("--swarm-keys", type=Path, default=None, metavar="FILE",
                     help="public keys by id: only messages signed by their vehicle are shown, "
                     "and --operator-key must be the operator's")  # fmt: skip
    p.set_defaults(func=run)


def operator_auth(
    args: argparse.Namespace, mission: Mission
) -> tuple[Signer | None, BusAuth | None]:
    """(signer of the keys' commands, verifier of the view) from --keys / --operator-key /
    --swarm-keys; (None, None) without any: the view shows everything, and the keys refuse to
    send to a signed swarm."""
    from companion.security.config import bus_auth, listener_auth, resolve
    from companion.security.envelope import Signer
    from companion.security.keys import OPERATOR, load_private_key

    if args.keys is None and args.swarm_keys is None:
        if args.operator_key is None:
            return None, None
        return Signer(OPERATOR, load_private_key(args.operator_key)), None
    if args.keys is None and args.operator_key is None:  # a verified view, keys refused
        return None, listener_auth(args.swarm_keys)
    opts = resolve(args.keys, args.operator_key, args.swarm_keys, OPERATOR, False)
    auth = bus_auth(opts, OPERATOR, mission.vehicle_ids)
    assert auth is not None and opts.swarm_keys_file is not None
    return auth.signer, listener_auth(opts.swarm_keys_file)


def run(args: argparse.Namespace) -> int:
    from companion.fly.monitor import Monitor

    mission = load_or_report(args.mission)
    if mission is None:
        return 2
    out: Path = args.out or Path("runs") / f"{mission.name}-monitor"
    try:
        bopts = broker_options(args)
        bopts.parse(args.broker)
        signer, view_auth = operator_auth(args, mission)
    except UsageError as exc:
        print(f"iapf monitor: {exc}", file=sys.stderr)
        return 2
    why = out_dir_problem(out)
    if why is not None:
        print(f"iapf monitor: {why}", file=sys.stderr)
        return 2
    timeout = args.timeout if args.timeout is not None else 300.0 + mission.sim.t_max_s
    monitor = Monitor(mission, args.broker, out, timeout, broker_options=bopts, signer=signer)
    monitor.progress.auth = view_auth
    return asyncio.run(monitor.run())
