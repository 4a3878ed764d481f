"""`iapf companion`: fly one vehicle of a mission over MAVLink, with the swarm on MQTT."""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys
from pathlib import Path

from companion.errors import MissionError, UsageError
from companion.security.config import add_broker_options, broker_options, resolve


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "companion",
        help="fly one vehicle of a mission (runs on its companion computer or a field laptop)",
        description="Fly one vehicle of MISSION: MAVLink to its autopilot, MQTT to the swarm.",
    )
    p.add_argument("--mission", required=True, type=Path, help="mission YAML file")
    p.add_argument("--vehicle", required=True, help="this vehicle's id in the mission")
    p.add_argument(
        "--connect",
        required=True,
        help="autopilot link: udpin://HOST:PORT, udpout://HOST:PORT, tcpout://HOST:PORT, "
        "serial:///dev/ttyACM0:57600",
    )
    p.add_argument(
        "--broker", required=True, help="swarm broker, mqtt://HOST:PORT or mqtts://[USER@]HOST:PORT"
    )
    add_broker_options(p)
    sec = p.add_argument_group("swarm security (docs/security.md)")
    sec.add_argument(
        "--keys",
        type=Path,
        default=None,
        metavar="DIR",
        help="key folder from `iapf security keys`: DIR/<vehicle>.key, DIR/swarm.keys",
    )
    sec.add_argument(
        "--key",
        type=Path,
        default=None,
        metavar="FILE",
        help="this vehicle's private key (signs its states and statuses)",
    )
    sec.add_argument(
        "--swarm-keys",
        type=Path,
        default=None,
        metavar="FILE",
        help="public keys by id of every vehicle and the operator",
    )
    sec.add_argument("--insecure", action="store_true",
                     help="fly with an unsigned bus: anyone who reaches the broker can steer")  # fmt: skip
    p.add_argument(
        "--signing-key",
        type=Path,
        default=None,
        metavar="FILE",
        help="MAVLink 2 signing with the autopilot: sign every message, refuse unsigned ones "
        "(a 32-byte key: `iapf signing-key --out FILE`; docs/security-mavlink.md)",
    )
    p.add_argument(
        "--provision-signing",
        action="store_true",
        help="first send the --signing-key to the autopilot over SETUP_SIGNING",
    )
    p.add_argument(
        "--link",
        choices=("pymavlink", "mavsdk"),
        default="pymavlink",
        help="MAVLink backend (mavsdk: PX4 only)",
    )
    p.add_argument("--no-arm", action="store_true", help="wait for a pilot to arm and take off")
    p.add_argument(
        "--log",
        type=Path,
        default=None,
        metavar="DIR",
        help="folder for this vehicle's logs (default: no logs)",
    )
    p.add_argument(
        "--gcs",
        default=None,
        metavar="URL",
        help="also send the autopilot's MAVLink to a ground station, udpout://HOST:PORT "
        "(default: none); with --log, both directions go to LOG/mavlink.tlog",
    )
    p.add_argument(
        "--rate", type=float, default=25.0, help="control rate, 20..100 [Hz of vehicle time]"
    )
    p.add_argument(
        "--state-rate", type=float, default=10.0, help="state messages on the bus [Hz], 10..--rate"
    )
    p.add_argument(
        "--escape",
        choices=("none", "rotating"),
        default=None,
        help="local-minimum escape: none = traditional APF, rotating = IAPF (default: the file's)",
    )
    p.add_argument(
        "--raise-limits",
        action="store_true",
        help="raise the autopilot's speed/acceleration limits (MPC_*/WPNAV_*) that are below "
        "the mission's (none is lowered); without it the companion flies within them",
    )
    p.add_argument(
        "--on-stop",
        choices=("hold", "land"),
        default="hold",
        help="what the vehicle does when the companion is stopped mid-flight",
    )
    p.add_argument(
        "--swarm-timeout",
        type=float,
        default=60.0,
        help="how long to wait for every vehicle [s of vehicle time]",
    )
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="the autopilot is an emulator in lockstep (`python -m sim_bridge --lockstep`): "
        "answer every telemetry step and exchange each step's states with the neighbours",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from companion.mavlink.tlog import gcs_address
    from companion.runtime import CompanionConfig

    if not 10.0 <= args.state_rate <= args.rate:
        print(f"iapf companion: --state-rate {args.state_rate:g}: expected 10..--rate Hz",
              file=sys.stderr)  # fmt: skip
        return 2
    if args.rate < 20.0 or args.rate > 100.0:
        print(f"iapf companion: --rate {args.rate:g}: expected 20..100 Hz", file=sys.stderr)
        return 2
    try:
        security = resolve(args.keys, args.key, args.swarm_keys, args.vehicle, args.insecure)
        gcs_address(args.gcs)
    except UsageError as exc:
        print(f"iapf companion: {exc}", file=sys.stderr)
        return 2
    cfg = CompanionConfig(
        mission_path=args.mission,
        vehicle_id=args.vehicle,
        connect=args.connect,
        broker=args.broker,
        link=args.link,
        no_arm=args.no_arm,
        log_dir=args.log,
        gcs=args.gcs,
        rate_hz=args.rate,
        state_hz=args.state_rate,
        raise_limits=args.raise_limits,
        escape=args.escape,
        stop_action=args.on_stop,
        swarm_timeout_s=args.swarm_timeout,
        signing_key_path=args.signing_key,
        provision_signing=args.provision_signing,
        security=security,
        broker_options=broker_options(args),
        lockstep=args.lockstep,
    )
    if args.provision_signing and args.signing_key is None:
        print("iapf companion: --provision-signing needs --signing-key FILE", file=sys.stderr)
        return 2
    try:
        return asyncio.run(_main(cfg))
    except MissionError as exc:
        for line in str(exc).splitlines():
            print(f"iapf companion: {line}", file=sys.stderr)
        return 2
    except UsageError as exc:
        print(f"iapf companion: {exc}", file=sys.stderr)
        return 2


async def _main(cfg: object) -> int:
    from companion.runtime import Companion, CompanionConfig

    assert isinstance(cfg, CompanionConfig)
    comp = Companion(cfg)
    loop = asyncio.get_running_loop()
    task = asyncio.current_task()
    assert task is not None

    def on_signal() -> None:
        # the first stops a vehicle flying the formation under the law, then hands it to
        # the autopilot's hold; otherwise (and on the second) the autopilot takes over at once
        if not comp.interrupt():
            task.cancel()

    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, on_signal)
    from companion.fly.parent import watch_parent

    watch_parent(task.cancel)  # as on SIGTERM: hold the vehicle, write the logs, exit
    try:
        return await comp.run()
    except asyncio.CancelledError:
        return 130  # stopped before the vehicle link was up
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
