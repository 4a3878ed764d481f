"""`iapf run FILE`: the whole stack here: broker, emulator or SITL firmware, N companions."""

from __future__ import annotations

import argparse
import asyncio
import math
import sys
from pathlib import Path
from typing import Literal

from companion.cli.common import add_companion_options, load_or_report, out_dir_problem
from companion.errors import IapfError, UsageError
from companion.mission import Mission
from companion.security.config import add_broker_options, broker_options

# The firmware's environment variables (companion.fly.sitl.ENV_VARS; imported lazily, it is heavy)
ENV_VARS = {"arducopter": "IAPF_ARDUCOPTER_SITL", "px4": "IAPF_PX4_SITL"}


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "run",
        help="fly a mission end to end: broker + emulator or SITL firmware + N companions",
        description=(
            "Start a broker (embedded amqtt unless --broker), the mission's vehicles (the "
            "sim_bridge emulator, or with --sim arducopter|px4 one real SITL process per vehicle "
            "at its start position, see docs/sitl.md) and one companion process per vehicle; show "
            "live progress; write the run folder (summary.json as `iapf simulate`, plots, "
            "per-vehicle logs). Exit 0 when the mission succeeded, 1 when not, 2 on bad input, "
            "130 when interrupted."
        ),
    )
    p.add_argument("file", type=Path, metavar="FILE", help="mission YAML file")
    p.add_argument(
        "--sim",
        choices=("emulator", "arducopter", "px4"),
        default="emulator",
        help="the vehicles: the sim_bridge emulator (default), ArduCopter SITL or PX4 SIH",
    )
    p.add_argument(
        "--arducopter",
        type=Path,
        default=None,
        metavar="PATH",
        help=f"ArduCopter SITL: a folder with arducopter + copter.parm, or the binary "
        f"(default: env {ENV_VARS['arducopter']})",
    )
    p.add_argument(
        "--px4",
        type=Path,
        default=None,
        metavar="PATH",
        help=f"PX4 SITL: the build folder with bin/px4 and etc/ (default: env {ENV_VARS['px4']})",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        metavar="N",
        help="emulator: seed of its random draws (estimator error, EKF origins, faults); "
        "another seed flies another sample of the same noise",
    )
    p.add_argument(
        "--fidelity",
        choices=("firmware", "ideal"),
        default="firmware",
        help="emulator: the autopilots' own position controllers, estimator error and boot "
        "as measured on SITL (default), or exact point masses",
    )
    p.add_argument(
        "--sitl-instance-base",
        type=int,
        default=0,
        metavar="K",
        help="SITL instance of the first vehicle (ports follow it; PX4: K + N - 1 <= 9)",
    )
    p.add_argument(
        "--speedup",
        type=speedup_arg,
        default=1.0,
        metavar="X|max",
        help="emulator: the ceiling of simulated time / wall time, or max (as fast as the "
        "machine allows); in lockstep a busy machine slows simulated time down instead of "
        "letting the physics run ahead of the companions. SITL runs in real time",
    )
    p.add_argument(
        "--no-lockstep",
        action="store_true",
        help="emulator: let simulated time follow the wall clock x speedup instead of "
        "running in lockstep with the companions (the results then depend on machine load)",
    )
    p.add_argument(
        "--broker",
        default=None,
        metavar="URL",
        help="use this broker, mqtt://HOST:PORT (default: start the embedded amqtt broker on a "
        "free 127.0.0.1 port)",
    )
    add_broker_options(p)
    p.add_argument(
        "--keys",
        type=Path,
        default=None,
        metavar="DIR",
        help="sign the bus with these keys (`iapf security keys`); default: fresh keys in the "
        "run folder's keys/ (the emulator's MAVLink 2 signing keys are always fresh ones there)",
    )
    p.add_argument(
        "--insecure",
        action="store_true",
        help="fly with an unsigned swarm bus and unsigned MAVLink (no keys)",
    )
    p.add_argument(
        "--autopilot",
        choices=("px4", "ardupilot"),
        default=None,
        help="the autopilot the emulator speaks like (default: px4); with --sim it follows "
        "the firmware",
    )
    add_companion_options(p)
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="DIR",
        help="run folder (default: runs/<mission>-<run|arducopter|px4>-<escape>/)",
    )
    p.add_argument(
        "--base-port",
        type=int,
        default=None,
        metavar="PORT",
        help="first emulator UDP port (default: a free run of ports)",
    )
    p.add_argument(
        "--gcs-port",
        type=int,
        default=None,
        metavar="PORT",
        help="emulator also streams to 127.0.0.1:PORT for QGroundControl (default: none)",
    )
    p.add_argument(
        "--keep-autopilot-limits",
        action="store_true",
        help="do not configure the emulated autopilots' speed/acceleration limits for the mission",
    )
    p.add_argument(
        "--gcs",
        default=None,
        metavar="URL",
        help="forward every vehicle's MAVLink to a ground station, udpout://HOST:PORT, e.g. "
        "QGroundControl's udpout://127.0.0.1:14550 (default: none)",
    )
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots (faster)")
    p.add_argument(
        "--timeout",
        type=float,
        default=None,
        metavar="S",
        help="give up after this many wall s [s] (default: 120 + (t_max_s + 180) / speedup)",
    )
    f = p.add_argument_group(
        "faults (emulator only; each overrides the mission's sim.faults, docs/missions.md)"
    )
    for name, metavar, what in FAULT_OPTIONS:
        f.add_argument(f"--{name.replace('_', '-')}", type=float, default=None, metavar=metavar,
                       dest=f"fault_{name}", help=what)  # fmt: skip
    f.add_argument(
        "--clock-offsets-s",
        type=seconds_list,
        default=None,
        metavar="S0,S1,...",
        dest="fault_clock_offsets_s",
        help="seconds added to vehicle i's SYSTEM_TIME clock, in the mission's order (missing: "
        "0): autopilots whose clocks disagree, as ArduCopter SITL instances do by up to 1 s",
    )
    p.set_defaults(func=run)


# iapf emulate's fault options, as the mission's sim.faults names them
FAULT_OPTIONS: tuple[tuple[str, str, str], ...] = (
    ("loss", "P", "drop each datagram with probability P, both ways [probability: 0 <= P < 1]"),
    ("latency_ms", "MS", "one-way link latency [ms]"),
    ("jitter_ms", "MS", "extra uniform latency 0..J [ms]"),
    ("gps_noise_m", "M", "white noise on GPS_RAW_INT positions, 1 sigma [m]"),
    ("pos_drift_m", "M", "slowly wandering error of the reported positions, 1 sigma [m]"),
    ("wind_m_s", "M/S", "mean wind [m/s]"),
    ("wind_from_deg", "DEG", "where the wind blows from [deg, 270 = west]"),
    ("gust_m_s", "M/S", "gust intensity, 1 sigma [m/s]"),
)


def emulator_fault_args(args: argparse.Namespace, mission: Mission) -> tuple[str, ...] | str:
    """The emulator's command-line fault options: the mission's sim.faults with the command
    line's on top; a one-line problem when one is out of range (as the mission's would be)."""
    from pydantic import ValidationError

    from companion.mission.schema import Faults

    given = {n: getattr(args, f"fault_{n}") for n, _, _ in FAULT_OPTIONS}
    given["clock_offsets_s"] = getattr(args, "fault_clock_offsets_s", None)
    given = {n: v for n, v in given.items() if v is not None}
    try:
        faults = Faults.model_validate({**mission.sim.faults.model_dump(), **given})
    except ValidationError as exc:
        err = exc.errors()[0]
        name = str(err["loc"][0])
        return f"--{name.replace('_', '-')} {err['input']}: {err['msg']}"
    if args.sim != "emulator" and faults != Faults():
        return f"faults ({', '.join(sorted(given) or ['sim.faults'])}) are emulator options"
    out: list[str] = []
    for opt, value in (
        ("--loss", faults.loss),
        ("--latency-ms", faults.latency_ms),
        ("--jitter-ms", faults.jitter_ms),
        ("--gps-noise-m", faults.gps_noise_m),
        ("--pos-drift-m", faults.pos_drift_m),
        ("--gust-m-s", faults.gust_m_s),
    ):
        if value:
            out += [opt, f"{value:g}"]
    if faults.wind_m_s:
        out += ["--wind", f"{faults.wind_m_s:g},{faults.wind_from_deg:g}"]
    if faults.clock_offsets_s:
        n = len(mission.vehicles)
        if len(faults.clock_offsets_s) > n:
            return f"--clock-offsets-s: {len(faults.clock_offsets_s)} values for {n} vehicles"
        out += ["--clock-offsets-s", ",".join(f"{x:.9g}" for x in faults.clock_offsets_s)]
    return tuple(out)


def seconds_list(text: str) -> list[float]:
    """``S0,S1,...``: finite seconds."""
    try:
        vals = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected S0,S1,... in seconds (got {text!r})") from None
    if not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"expected finite seconds (got {text!r})")
    return vals


Autopilot = Literal["px4", "ardupilot"]
SIM_AUTOPILOT: dict[str, Autopilot] = {"arducopter": "ardupilot", "px4": "px4"}


def speedup_arg(text: str) -> float:
    """``--speedup``: a number, or ``max`` (inf)."""
    if text.strip().lower() == "max":
        return math.inf
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or max (got {text!r})") from None


def sim_problem(args: argparse.Namespace) -> str | None:
    """What is wrong with the --sim combination of options, or None."""
    if args.sim == "emulator":
        if args.arducopter is not None or args.px4 is not None:
            return "--arducopter / --px4 go with --sim arducopter / --sim px4"
        return None
    if args.speedup != 1.0:
        return (
            f"--speedup {args.speedup:g}: --sim {args.sim} flies real firmware in real time "
            "(--speedup 1)"
        )
    if args.no_lockstep:
        return f"--no-lockstep: --sim {args.sim} always runs in real time"
    if args.autopilot not in (None, SIM_AUTOPILOT[args.sim]):
        return f"--autopilot {args.autopilot} contradicts --sim {args.sim}"
    if args.base_port is not None or args.gcs_port is not None:
        return "--base-port / --gcs-port are emulator options (SITL ports: docs/sitl.md)"
    if args.link == "mavsdk" and args.sim != "px4":
        return "--link mavsdk drives PX4 only (use --sim px4)"
    other = "px4" if args.sim == "arducopter" else "arducopter"
    if getattr(args, other) is not None:
        return f"--{other} does not go with --sim {args.sim}"
    return None


def run(args: argparse.Namespace) -> int:
    mission = load_or_report(args.file)
    if mission is None:
        return 2
    escape = args.escape or mission.escape.method
    kind = "run" if args.sim == "emulator" else args.sim
    out: Path = args.out or Path("runs") / f"{mission.name}-{kind}-{escape}"
    why = sim_problem(args) or out_dir_problem(out)
    if why is not None:
        print(f"iapf run: {why}", file=sys.stderr)
        return 2
    autopilot: Autopilot = SIM_AUTOPILOT.get(args.sim, args.autopilot or "px4")
    if args.link == "mavsdk" and autopilot != "px4":
        print("iapf run: --link mavsdk drives PX4 only (use --autopilot px4)", file=sys.stderr)
        return 2
    faults = emulator_fault_args(args, mission)
    if isinstance(faults, str):
        print(f"iapf run: {faults}", file=sys.stderr)
        return 2
    lockstep = args.sim == "emulator" and not args.no_lockstep
    if not (0.1 <= args.speedup <= 50 or (lockstep and math.isinf(args.speedup))):
        print(
            f"iapf run: --speedup {args.speedup:g}: expected 0.1..50"
            + (" or max" if lockstep else " (max needs lockstep)"),
            file=sys.stderr,
        )
        return 2
    try:
        if args.insecure and args.keys is not None:
            raise UsageError("--insecure does not go with --keys")
        bopts = broker_options(args)
        if args.broker is not None:
            bopts.parse(args.broker)
        elif bopts.argv():
            raise UsageError("--broker-* options go with --broker (the embedded one is plain)")
        from companion.mavlink.tlog import gcs_address

        gcs_address(args.gcs)
        from companion.fly.sitl import check_instances, find_firmware
        from companion.fly.supervisor import RunOptions, Supervisor

        firmware = None
        if args.sim != "emulator":
            firmware = find_firmware(args.sim, getattr(args, args.sim))
            check_instances(args.sim, args.sitl_instance_base, len(mission.vehicles))

        opts = RunOptions(
            mission_path=args.file,
            out_dir=out,
            speedup=args.speedup,
            broker=args.broker,
            autopilot=autopilot,
            escape=escape,
            link=args.link,
            rate_hz=args.rate,
            state_hz=args.state_rate,
            base_port=args.base_port,
            plots=not args.no_plots,
            timeout_s=args.timeout,
            gcs_port=args.gcs_port,
            # real firmware keeps what PARAM_SET writes: its limits are not changed for a run
            raise_limits=args.sim == "emulator" and not args.keep_autopilot_limits,
            sim=args.sim,
            firmware=firmware,
            sitl_instance_base=args.sitl_instance_base,
            emulator_faults=faults,
            fidelity=args.fidelity,
            seed=args.seed,
            insecure=args.insecure,
            keys_dir=args.keys,
            broker_options=bopts,
            gcs=args.gcs,
            lockstep=lockstep,
        )
        return asyncio.run(Supervisor(mission, opts).run())
    except UsageError as exc:
        print(f"iapf run: {exc}", file=sys.stderr)
        return 2
    except IapfError as exc:  # the vehicles never came up (a SITL instance exited, timed out)
        print(f"iapf run: {exc}", file=sys.stderr)
        return 1
