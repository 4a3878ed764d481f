"""`iapf fly MISSION --fleet FLEET`: fly a real fleet from this laptop, one companion per vehicle."""

from __future__ import annotations

import argparse
import asyncio
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from companion.cli.common import add_companion_options, load_or_report, out_dir_problem
from companion.errors import IapfError, MissionError, UsageError
from companion.security.config import BrokerOptions, add_broker_options

if TYPE_CHECKING:
    from companion.fly.fleet import Fleet
    from companion.mission import Mission


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "fly",
        help="fly a mission with a real fleet: one companion per vehicle on this laptop",
        description=(
            "Start one companion per vehicle of MISSION on this machine, each on the autopilot "
            "link its FLEET file names, all on the fleet's broker (or one started here); show "
            "the same live view, keys and run folder as `iapf run`. Each companion arms and "
            "climbs to its start altitude by itself, then waits for the whole swarm (see "
            "docs/companion.md). Ctrl-C: every vehicle holds, logs are flushed, the report is "
            "written. Exit 0 success, 1 the mission did not succeed, 2 bad input, 130 "
            "interrupted."
        ),
    )
    p.add_argument("file", type=Path, metavar="MISSION", help="mission YAML file")
    p.add_argument(
        "--fleet",
        type=Path,
        required=True,
        metavar="FILE",
        help="fleet YAML file: vehicle id -> connection, broker, security (docs/companion.md)",
    )
    p.add_argument(
        "--broker",
        default=None,
        metavar="URL",
        help="swarm broker mqtt://HOST:PORT (default: the fleet's, else one started here)",
    )
    p.add_argument(
        "--no-arm",
        action="store_true",
        help="the companions wait for a pilot to arm and take off each vehicle",
    )
    add_companion_options(p)
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="DIR",
        help="run folder (default: runs/<mission>-fly-<escape>/)",
    )
    p.add_argument(
        "--gcs",
        default=None,
        metavar="URL",
        help="forward every vehicle's MAVLink to a ground station, udpout://HOST:PORT, e.g. "
        "QGroundControl's udpout://127.0.0.1:14550 (default: none)",
    )
    add_broker_options(p)
    p.add_argument(
        "--keys",
        type=Path,
        default=None,
        metavar="DIR",
        help="sign the bus with these keys (`iapf security keys`; default: the fleet file's "
        "security.keys, else fresh keys in the run folder's keys/)",
    )
    p.add_argument(
        "--insecure",
        action="store_true",
        help="fly with an unsigned swarm bus (anyone on the broker can steer the swarm)",
    )
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots (faster)")
    p.add_argument(
        "--skip-preflight",
        action="store_true",
        help="fly without `iapf preflight` first (it runs by default and a failing vehicle "
        "stops the flight before anything arms)",
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=None,
        metavar="S",
        help="hold every vehicle and stop after this many wall s [s] (default: 300 + t_max_s)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from companion.fly.fleet import load_fleet
    from companion.fly.supervisor import MAVSDK_UNSIGNED, RunOptions, Supervisor
    from companion.mavlink.tlog import gcs_address

    mission = load_or_report(args.file)
    if mission is None:
        return 2
    try:
        fleet = load_fleet(args.fleet, mission)
    except MissionError as exc:
        for problem in exc.problems:
            print(f"{args.fleet}: {problem}", file=sys.stderr)
        return 2
    escape = args.escape or mission.escape.method
    out: Path = args.out or Path("runs") / f"{mission.name}-fly-{escape}"
    broker = args.broker or fleet.broker
    sec, here = fleet.security, args.fleet.parent
    keys_dir = args.keys if args.keys is not None else sec.path("keys", here)
    insecure = args.insecure or (sec.insecure and args.keys is None)
    bopts = BrokerOptions(*(
        getattr(args, name) or sec.path(name, here)
        for name in ("broker_ca", "broker_cert", "broker_key", "broker_credentials")
    ))  # fmt: skip
    try:
        if insecure and keys_dir is not None:
            raise UsageError("--insecure does not go with --keys (or the fleet's security.keys)")
        if broker is not None:
            bopts.parse(broker)
        elif bopts.argv():
            raise UsageError(
                "--broker-* options (or the fleet's security.broker_*) go with a broker "
                "(--broker or the fleet's broker:); the one started here is plain"
            )
    except UsageError as exc:
        print(f"iapf fly: {exc}", file=sys.stderr)
        return 2
    signing_keys = fleet.signing_keys(args.fleet.parent)
    why = out_dir_problem(out)
    try:
        gcs_address(args.gcs)
    except UsageError as exc:
        why = str(exc)
    if args.link == "mavsdk" and signing_keys:
        why = (f"{MAVSDK_UNSIGNED}: the fleet signs {', '.join(sorted(signing_keys))} "
               "(use --link pymavlink, or drop their signing_key)")  # fmt: skip
    if why is not None:
        print(f"iapf fly: {why}", file=sys.stderr)
        return 2
    try:
        if not preflight_passed(args, mission, fleet):
            return 1
    except UsageError as exc:
        print(f"iapf fly: {exc}", file=sys.stderr)
        return 2
    opts = RunOptions(
        mission_path=args.file,
        out_dir=out,
        broker=broker,
        escape=escape,
        link=args.link,
        rate_hz=args.rate,
        state_hz=args.state_rate,
        plots=not args.no_plots,
        timeout_s=args.timeout if args.timeout is not None else 300.0 + mission.sim.t_max_s,
        raise_limits=False,  # a real autopilot keeps what PARAM_SET writes
        sim="fleet",
        connect_urls={vid: v.connect for vid, v in fleet.vehicles.items()},
        no_arm=args.no_arm,
        signing_keys=signing_keys,
        provision_signing=fleet.provision_signing(),
        insecure=insecure,
        keys_dir=keys_dir,
        broker_options=bopts,
        gcs=args.gcs,
        producer="iapf fly",
        record={
            "fleet": str(args.fleet.resolve()),
            "fleet_autopilots": {vid: v.autopilot for vid, v in fleet.vehicles.items()},
            "fleet_connections": {vid: v.connect for vid, v in fleet.vehicles.items()},
            "fleet_signing_keys": {vid: str(p) for vid, p in signing_keys.items()},
        },
    )
    try:
        return asyncio.run(Supervisor(mission, opts).run())
    except UsageError as exc:
        print(f"iapf fly: {exc}", file=sys.stderr)
        return 2
    except IapfError as exc:
        print(f"iapf fly: {exc}", file=sys.stderr)
        return 1


def preflight_passed(args: argparse.Namespace, mission: Mission, fleet: Fleet) -> bool:
    """`iapf preflight` on the fleet with its default thresholds; False (and why, on screen)
    when a vehicle fails. ``--skip-preflight`` skips it, loudly."""
    from companion.cli.preflight import check_fleet, preflight_defaults

    if args.skip_preflight:
        print(
            "iapf fly: WARNING: --skip-preflight: no vehicle was checked before arming",
            file=sys.stderr,
        )
        return True
    targets = {vid: v.connect for vid, v in fleet.vehicles.items()}
    expected = {vid: v.autopilot for vid, v in fleet.vehicles.items() if v.autopilot}
    pre = preflight_defaults(signing_key=getattr(args, "signing_key", None))
    if check_fleet(mission, targets, expected, pre):
        return True
    print("iapf fly: preflight failed (above): nothing armed; fix it or --skip-preflight",
          file=sys.stderr)  # fmt: skip
    return False
