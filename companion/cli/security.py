"""`iapf security`: swarm keys, broker configuration for mosquitto, signed operator commands."""

from __future__ import annotations

import argparse
import asyncio
import secrets
import sys
from pathlib import Path

from companion.cli.common import load_or_report
from companion.errors import UsageError
from companion.security.config import add_broker_options, broker_options


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "security",
        help="swarm keys, a mosquitto configuration, signed operator commands",
        description="Security tooling for a mission's swarm bus (docs/security.md).",
    )
    s = p.add_subparsers(dest="security_command", metavar="ACTION", required=True)

    k = s.add_parser(
        "keys",
        help="generate one Ed25519 key per vehicle and the operator, and the swarm key file",
        description="Write DIR/<vehicle>.key and DIR/operator.key (private, mode 0600: copy each "
        "to its own machine only) and DIR/swarm.keys (public keys by id: copy it everywhere).",
    )
    k.add_argument("mission", type=Path, metavar="MISSION", help="mission YAML file")
    k.add_argument("--out", type=Path, required=True, metavar="DIR", help="key folder to write")
    k.set_defaults(func=_keys)

    m = s.add_parser(
        "mosquitto",
        help="write a mosquitto password file, ACL and config for a mission",
        description="Write DIR/passwords (one random password per vehicle and the operator, "
        "hashed), DIR/acl (each vehicle may publish only its own topics, only the operator the "
        "command topic), DIR/mosquitto.conf, and DIR/credentials/<id> (USER:PASSWORD, mode "
        "0600, for --broker-credentials).",
    )
    m.add_argument("mission", type=Path, metavar="MISSION", help="mission YAML file")
    m.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="folder for the password file, ACL, config and credentials")  # fmt: skip
    m.add_argument("--port", type=int, default=8883, help="listener port [8883]")
    m.add_argument("--cert", type=Path, default=None, help="broker certificate (PEM): TLS on")
    m.add_argument("--cert-key", type=Path, default=None, help="the certificate's key (PEM)")
    m.set_defaults(func=_mosquitto)

    c = s.add_parser(
        "command",
        help="send a signed swarm command (abort, hold, land) as the operator",
    )
    c.add_argument("mission", type=Path, metavar="MISSION", help="mission YAML file")
    c.add_argument("command", choices=("abort", "hold", "land"))
    c.add_argument("--broker", required=True, help="mqtt://HOST:PORT or mqtts://[USER@]HOST:PORT")
    c.add_argument("--keys", type=Path, default=None, metavar="DIR",
                   help="key folder: DIR/operator.key and DIR/swarm.keys")  # fmt: skip
    c.add_argument("--key", type=Path, default=None, metavar="FILE", help="operator key")
    c.add_argument("--swarm-keys", type=Path, default=None, metavar="FILE",
                   help="public keys by id (checks that --key is the operator's)")  # fmt: skip
    c.add_argument("--insecure", action="store_true", help="send it unsigned")
    add_broker_options(c)
    c.set_defaults(func=_command)


def _keys(args: argparse.Namespace) -> int:
    from companion.security.keys import generate

    mission = load_or_report(args.mission)
    if mission is None:
        return 2
    try:
        paths = generate(mission.vehicle_ids, args.out, mission=mission.name)
    except UsageError as exc:
        print(f"iapf security keys: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"iapf security keys: {args.out}: {exc.strerror}", file=sys.stderr)
        return 2
    for key_id, path in paths.items():
        print(f"{key_id:>10}  {path}")
    return 0


def _mosquitto(args: argparse.Namespace) -> int:
    from companion.security.mosquitto import write_mosquitto_files

    mission = load_or_report(args.mission)
    if mission is None:
        return 2
    if (args.cert is None) != (args.cert_key is None):
        print("iapf security mosquitto: --cert and --cert-key go together", file=sys.stderr)
        return 2
    try:
        files = write_mosquitto_files(
            mission.name, mission.vehicle_ids, args.out, port=args.port,
            cert=args.cert, cert_key=args.cert_key, token=secrets.token_urlsafe,
        )  # fmt: skip
    except (UsageError, OSError) as exc:
        print(f"iapf security mosquitto: {exc}", file=sys.stderr)
        return 2
    for name, path in files.items():
        print(f"{name:>12}  {path}")
    return 0


def _command(args: argparse.Namespace) -> int:
    """`iapf swarm`'s signed operator command, with the mission given as its file."""
    from companion.errors import PeerError
    from companion.fly.operator import operator_command, send_command
    from companion.security.config import bus_auth, resolve
    from companion.security.keys import OPERATOR

    mission = load_or_report(args.mission)
    if mission is None:
        return 2
    try:
        opts = resolve(args.keys, args.key, args.swarm_keys, OPERATOR, args.insecure)
        auth = bus_auth(opts, OPERATOR, mission.vehicle_ids)
        broker = broker_options(args).parse(args.broker)
    except UsageError as exc:
        print(f"iapf security command: {exc}", file=sys.stderr)
        return 2
    signer = None if auth is None else auth.signer
    cmd = operator_command(args.command, signed=signer is not None)
    try:
        asyncio.run(send_command(broker, mission.name, cmd, signer=signer, timeout_s=10.0))
    except PeerError as exc:
        print(f"iapf security command: {exc}", file=sys.stderr)
        return 1
    print(f"sent {args.command} to {mission.name}")
    return 0
