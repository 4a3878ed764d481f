"""Real autopilot firmware under `iapf run --sim`: homes, launch, readiness and teardown of SITL.

One process per mission vehicle, ArduCopter SITL (built-in physics) or PX4 SITL with SIH,
booted at the vehicle's mission start point, each in its own working directory:

    mission ─► mission_homes() ─► plan_instances() ─► SitlFleet (async with):
                                      argv, env, dir     start ─► probe until ready ─► ... ─► stop

``mission_homes`` and ``plan_instances`` are pure; ``SitlFleet`` owns the processes. The firmware
is never looked for in a fixed place: ``find_firmware`` takes a path given by the user
(``--arducopter`` / ``--px4``) or the environment variable a user would set
(``IAPF_ARDUCOPTER_SITL`` / ``IAPF_PX4_SITL``).

Every process runs in its own session (Ctrl-C in the terminal reaches ``iapf run`` only), gets
SIGTERM and then SIGKILL when the fleet is left (also on errors and cancellation), is killed by
the kernel if ``iapf run`` itself dies (PR_SET_PDEATHSIG on Linux), and by an ``atexit`` hook if
the interpreter exits with one still running.
"""

from __future__ import annotations

import asyncio
import atexit
import contextlib
import ctypes
import logging
import math
import os
import shlex
import signal
import socket
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Literal, cast

import pymap3d
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.core.formation import heading_rad
from companion.errors import PeerError, UsageError, WaitTimeout
from companion.mission import Mission

log = logging.getLogger(__name__)

SimKind = Literal["arducopter", "px4"]
Readiness = Literal["position", "armable"]

ENV_VARS: dict[SimKind, str] = {"arducopter": "IAPF_ARDUCOPTER_SITL", "px4": "IAPF_PX4_SITL"}
ARDUCOPTER_TCP_BASE = 5760  # SERIAL0 of instance i: 5760 + 10 i (the companion's link)
ARDUCOPTER_PROBE_OFFSET = 2  # SERIAL1: 5762 + 10 i (the readiness probe; SERIAL0 takes 1 client)
PX4_OFFBOARD_BASE = 14540  # PX4 instance i sends its onboard/API link to UDP 14540 + i
PX4_LOCAL_BASE = 14580  # ... from UDP 14580 + i, which it binds
PX4_MAX_INSTANCE = 9  # every PX4 instance above 9 sends to the same port 14549
PX4_AIRFRAME = "10040"  # sihsim_quadx
PX4_BIN_DIR = "px4-bin"  # in the run's sitl folder: px4 and its px4-<command> links

# MAVLink ids the probe uses
_MSG_GPS_GLOBAL_ORIGIN = 49
_MSG_HOME_POSITION = 242
_MSG_GLOBAL_POSITION_INT = 33
_MSG_LOCAL_POSITION_NED = 32
_MSG_SYS_STATUS = 1
_PREARM_BIT = 0x10000000  # MAV_SYS_STATUS_PREARM_CHECK
_PROBE_SYSID, _PROBE_COMPID = 254, 190


# ---------------------------------------------------------------------------------------- homes


@dataclass(frozen=True, slots=True)
class Home:
    """Where one vehicle boots: WGS-84 [deg], altitude AMSL [m], compass heading [deg, CW from N]."""

    vehicle_id: str
    lat_deg: float
    lon_deg: float
    alt_m: float
    heading_deg: float

    @property
    def ardupilot(self) -> str:
        """ArduPilot SITL's ``--home lat,lon,alt,heading``."""
        return f"{self.lat_deg:.8f},{self.lon_deg:.8f},{self.alt_m:.3f},{self.heading_deg:.1f}"

    @property
    def px4(self) -> str:
        """``LAT,LON,ALT`` (PX4_HOME_LAT / _LON / _ALT)."""
        return f"{self.lat_deg:.8f},{self.lon_deg:.8f},{self.alt_m:.3f}"


def compass_heading_deg(mission: Mission) -> float:
    """The formation heading as a compass heading [deg, CW from north, 0..360)."""
    return round((90.0 - math.degrees(heading_rad(mission))) % 360.0, 6) % 360.0


def mission_homes(mission: Mission) -> tuple[Home, ...]:
    """Each vehicle's home: its ``start_m`` (x east, y north) on the ground (z = 0) of the
    mission ENU frame at ``origin``, through pymap3d, facing the formation heading."""
    o = mission.origin
    heading = compass_heading_deg(mission)
    homes = []
    for v in mission.vehicles:
        lat, lon, alt = pymap3d.enu2geodetic(
            v.start_m[0], v.start_m[1], 0.0, o.lat_deg, o.lon_deg, o.alt_m
        )
        homes.append(Home(v.id, float(lat), float(lon), float(alt), heading))
    return tuple(homes)


def distance_m(home: Home, point: tuple[float, float, float]) -> float:
    """Straight-line distance from ``home`` to a WGS-84 (lat, lon, alt AMSL) point [m]."""
    e, n, u = pymap3d.geodetic2enu(*point, home.lat_deg, home.lon_deg, home.alt_m)
    return float(math.sqrt(e * e + n * n + u * u))


# ------------------------------------------------------------------------------------- firmware


@dataclass(frozen=True, slots=True)
class Firmware:
    """One autopilot build: the binary, plus ArduCopter's defaults file or PX4's etc/ folder."""

    kind: SimKind
    binary: Path
    data: Path  # ArduCopter: copter.parm; PX4: the etc/ folder (ROMFS)


def find_firmware(
    kind: SimKind, given: Path | None, environ: Mapping[str, str] | None = None
) -> Firmware:
    """The firmware from ``given`` (the command-line option) or the environment variable.

    ArduCopter: a folder holding ``arducopter`` and ``copter.parm``, or the binary itself
    (``copter.parm`` beside it). PX4: the build folder holding ``bin/px4`` and ``etc/``, or
    ``bin/px4`` itself. Raises UsageError naming what is missing.
    """
    env = os.environ if environ is None else environ
    var = ENV_VARS[kind]
    option = f"--{kind}"
    if given is None:
        text = env.get(var, "").strip()
        if not text:
            raise UsageError(
                f"--sim {kind} needs the firmware: give {option} PATH or set {var} "
                "(see docs/sitl.md)"
            )
        where, path = f"{var}={text}", Path(text).expanduser()
    else:
        where, path = f"{option} {given}", given.expanduser()
    path = path.resolve()
    if kind == "arducopter":
        binary = path / "arducopter" if path.is_dir() else path
        defaults = binary.parent / "copter.parm"
        if not binary.is_file() or not os.access(binary, os.X_OK):
            raise UsageError(f"{where}: no executable ArduCopter SITL binary at {binary}")
        if not defaults.is_file():
            raise UsageError(f"{where}: no copter.parm (the SITL defaults) beside {binary}")
        return Firmware(kind, binary, defaults)
    root = path.parent.parent if path.is_file() else path
    binary, etc = root / "bin" / "px4", root / "etc"
    if not binary.is_file() or not os.access(binary, os.X_OK):
        raise UsageError(f"{where}: no executable {binary} (expected a PX4 build folder)")
    if not (etc / "init.d-posix").is_dir():
        raise UsageError(f"{where}: no {etc}/init.d-posix (the PX4 ROMFS of that build)")
    return Firmware(kind, binary, etc)


# ----------------------------------------------------------------------------------------- plan


@dataclass(frozen=True, slots=True)
class InstanceSpec:
    """Everything needed to start one SITL instance and to talk to it."""

    vehicle_id: str
    kind: SimKind
    instance: int
    home: Home
    workdir: Path
    argv: tuple[str, ...]
    env: Mapping[str, str]  # set on top of the inherited environment
    connect_url: str  # for the companion
    probe: tuple[Literal["tcp", "udp"], int]  # where the readiness probe listens or connects
    binary: Path  # the firmware binary itself (PX4's argv[0] is a link to it, see px4_commands)

    @property
    def name(self) -> str:
        return f"{self.kind} instance {self.instance} ({self.vehicle_id})"

    @property
    def log_path(self) -> Path:
        return self.workdir / "sitl.log"


def check_instances(kind: SimKind, base: int, count: int) -> None:
    """UsageError unless ``base .. base+count-1`` are usable instance numbers for ``kind``."""
    if base < 0:
        raise UsageError(f"--sitl-instance-base {base}: expected >= 0")
    last = base + count - 1
    if kind == "px4" and last > PX4_MAX_INSTANCE:
        raise UsageError(
            f"PX4 instances {base}..{last}: PX4 sends every instance above "
            f"{PX4_MAX_INSTANCE} to the same UDP port; use --sitl-instance-base "
            f"<= {PX4_MAX_INSTANCE + 1 - count} for {count} vehicles"
        )
    if kind == "arducopter" and ARDUCOPTER_TCP_BASE + 10 * last + 3 > 65535:
        raise UsageError(f"ArduCopter instance {last}: its TCP ports would exceed 65535")


def plan_instances(
    firmware: Firmware,
    mission: Mission,
    sitl_dir: Path,
    *,
    instance_base: int = 0,
    start_time_s: int | None = None,
) -> list[InstanceSpec]:
    """One InstanceSpec per mission vehicle, in mission order (vehicle k = instance base + k).

    ArduCopter: ``--model + --speedup 1 --instance i --home ... --defaults copter.parm
    --serial0 tcp:0 --start-time T --sysid i+1`` (T: one UNIX second for every instance, so their
    GPS clocks agree). PX4: ``bin/px4 -i i -d etc`` with PX4_SYS_AUTOSTART=10040 (SIH quad),
    PX4_SIMULATOR=sihsim and PX4_HOME_LAT/LON/ALT, started through ``sitl_dir/px4-bin/px4``
    (see ``link_px4_commands``). Both in real time.
    """
    homes = mission_homes(mission)
    check_instances(firmware.kind, instance_base, len(homes))
    specs = []
    for k, home in enumerate(homes):
        i = instance_base + k
        workdir = sitl_dir / f"i{i}"
        if firmware.kind == "arducopter":
            if start_time_s is None:
                raise ValueError("ArduCopter instances need one common start_time_s")
            port = ARDUCOPTER_TCP_BASE + 10 * i
            argv: tuple[str, ...] = (
                str(firmware.binary),
                "--model", "+",
                "--speedup", "1",
                "--instance", str(i),
                "--home", home.ardupilot,
                "--defaults", str(firmware.data),
                "--serial0", "tcp:0",
                "--start-time", str(start_time_s),
                "--sysid", str(i + 1),
            )  # fmt: skip
            env: dict[str, str] = {}
            url = f"tcpout://127.0.0.1:{port}"
            probe: tuple[Literal["tcp", "udp"], int] = ("tcp", port + ARDUCOPTER_PROBE_OFFSET)
        else:
            # absolute: PX4 starts in its instance folder, where a relative RUN/ is not found
            px4 = sitl_dir.resolve() / PX4_BIN_DIR / "px4"
            argv = (str(px4), "-i", str(i), "-d", str(firmware.data))
            env = {
                "PX4_SYS_AUTOSTART": PX4_AIRFRAME,
                "PX4_SIMULATOR": "sihsim",
                "PX4_HOME_LAT": f"{home.lat_deg:.8f}",
                "PX4_HOME_LON": f"{home.lon_deg:.8f}",
                "PX4_HOME_ALT": f"{home.alt_m:.3f}",
            }
            url = f"udpin://0.0.0.0:{PX4_OFFBOARD_BASE + i}"
            probe = ("udp", PX4_OFFBOARD_BASE + i)
        specs.append(
            InstanceSpec(
                home.vehicle_id,
                firmware.kind,
                i,
                home,
                workdir,
                argv,
                env,
                url,
                probe,
                firmware.binary,
            )  # fmt: skip
        )
    return specs


def link_px4_commands(binary: Path, bin_dir: Path) -> None:
    """Make ``bin_dir`` a PX4 bin folder: ``px4`` -> the binary, ``px4-<command>`` -> it too,
    ``px4-alias.sh`` -> the build's.

    PX4 puts the folder of its argv[0] on PATH, and its startup script runs the module commands
    as ``px4-<command>``, which a build provides as symlinks to ``px4``. A copied or packed build
    often has them as plain files (the link text, not executable); these links work for both.
    """
    bin_dir.mkdir(parents=True, exist_ok=True)
    names = {"px4"} | {e.name for e in binary.parent.iterdir() if e.name.startswith("px4-")}
    for name in sorted(names):
        src = binary.parent / name
        target = src if name == "px4-alias.sh" else binary
        link = bin_dir / name
        if link.is_symlink() or link.exists():
            link.unlink()
        link.symlink_to(target)


def ports_in_use(spec: InstanceSpec) -> list[str]:
    """The ports this instance needs that something else holds (another SITL, usually)."""
    busy = []
    if spec.kind == "arducopter":  # try to bind, never connect: a SITL may be waiting for a client
        base = ARDUCOPTER_TCP_BASE + 10 * spec.instance
        for port in (base, base + 2, base + 3):
            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # TIME_WAIT is not busy
                try:
                    s.bind(("0.0.0.0", port))
                except OSError:
                    busy.append(f"TCP {port}")
    else:
        for port in (PX4_LOCAL_BASE + spec.instance, PX4_OFFBOARD_BASE + spec.instance):
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                try:
                    s.bind(("0.0.0.0", port))
                except OSError:
                    busy.append(f"UDP {port}")
    return busy


# ---------------------------------------------------------------------------------------- probe


@dataclass(slots=True)
class ProbeResult:
    """What one autopilot said on the probe link (positions: WGS-84 [deg], AMSL [m])."""

    sysid: int | None = None
    autopilot: int | None = None
    origin: tuple[float, float, float] | None = None
    home: tuple[float, float, float] | None = None
    position: tuple[float, float, float] | None = None
    local_ned_m: tuple[float, float, float] | None = None
    armable: bool = False
    statustext: list[str] = field(default_factory=list)

    def ready(self, until: Readiness) -> bool:
        """``position``: it knows where it is (origin, home, global and local position; ArduCopter
        sends LOCAL_POSITION_NED only once its EKF uses GPS, ~20 s after the origin is set);
        ``armable``: and its pre-arm checks pass."""
        known = None not in (self.sysid, self.origin, self.home, self.position, self.local_ned_m)
        return known and (until == "position" or self.armable)

    def missing(self, until: Readiness) -> str:
        parts = [
            name
            for name, value in (
                ("HEARTBEAT", self.sysid),
                ("GPS_GLOBAL_ORIGIN", self.origin),
                ("HOME_POSITION", self.home),
                ("GLOBAL_POSITION_INT", self.position),
                ("LOCAL_POSITION_NED", self.local_ned_m),
            )
            if value is None
        ]
        if until == "armable" and not self.armable:
            parts.append("SYS_STATUS pre-arm good")
        return ", ".join(parts) or "nothing"

    def on_message(self, msg: mavlink.MAVLink_message) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            if self.sysid is None and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID:
                self.sysid, self.autopilot = msg.get_srcSystem(), int(msg.autopilot)
            return
        if self.sysid is None or msg.get_srcSystem() != self.sysid or msg.get_srcComponent() != 1:
            return
        if kind == "GPS_GLOBAL_ORIGIN":
            self.origin = (msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1e3)
        elif kind == "HOME_POSITION":
            self.home = (msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1e3)
        elif kind == "GLOBAL_POSITION_INT" and (msg.lat or msg.lon):
            self.position = (msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1e3)
        elif kind == "LOCAL_POSITION_NED":
            self.local_ned_m = (float(msg.x), float(msg.y), float(msg.z))
        elif kind == "SYS_STATUS":
            # ArduPilot sets the bit in present/enabled/health, PX4 (main, 2026) in health only
            self.armable = bool(msg.onboard_control_sensors_health & _PREARM_BIT)
        elif kind == "STATUSTEXT":
            self.statustext = [*self.statustext[-19:], str(msg.text).rstrip("\x00")]


class _Probe(asyncio.DatagramProtocol):
    """A throw-away MAVLink peer: decodes what the autopilot sends, asks for what is missing."""

    def __init__(self) -> None:
        self.mav = mavlink.MAVLink(None, _PROBE_SYSID, _PROBE_COMPID)
        self.mav.robust_parsing = True
        self.result = ProbeResult()
        self.reply_to: tuple[str, int] | None = None
        self.transport: asyncio.DatagramTransport | None = None

    def feed(self, data: bytes) -> None:
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception:  # pymavlink raises bare errors on some garbage; a probe ignores it
            return
        for msg in msgs:
            if msg.get_type() not in ("BAD_DATA", "UNKNOWN"):
                self.result.on_message(msg)

    def requests(self) -> list[bytes]:
        """A REQUEST_MESSAGE for each message still needed (no HEARTBEAT: the probe is not a
        ground station the autopilot should miss when it goes)."""
        r, out = self.result, list[bytes]()
        if r.sysid is None:
            return out
        wanted = [_MSG_SYS_STATUS]
        wanted += [m for m, v in ((_MSG_GPS_GLOBAL_ORIGIN, r.origin), (_MSG_HOME_POSITION, r.home))
                   if v is None]  # fmt: skip
        wanted += [_MSG_GLOBAL_POSITION_INT, _MSG_LOCAL_POSITION_NED]
        for msg_id in wanted:
            cmd = self.mav.command_long_encode(
                r.sysid, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, msg_id, 0, 0, 0, 0, 0, 0
            )
            out.append(cmd.pack(self.mav))
        return out

    # datagram side (PX4: bind the offboard port, answer whoever sends MAVLink there)
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.DatagramTransport, transport)

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.reply_to = addr
        self.feed(data)

    def error_received(self, exc: Exception) -> None:
        log.debug("probe: %s", exc)


class _Exited(Exception):
    """The probed process is gone."""


async def probe(
    kind: Literal["tcp", "udp"],
    port: int,
    *,
    until: Readiness,
    timeout_s: float,
    alive: Callable[[], bool] = lambda: True,
) -> ProbeResult:
    """Talk to an autopilot until ``until`` holds, then disconnect; WaitTimeout after
    ``timeout_s`` naming what never came.

    tcp: connect to 127.0.0.1:port (retrying while it refuses). udp: bind 0.0.0.0:port and
    answer the address the autopilot sends from. ``alive`` is polled: when it turns false the
    probe gives up (the process it waits for has exited).
    """
    p = _Probe()
    loop = asyncio.get_running_loop()
    send: Callable[[bytes], None] | None = None
    writer: asyncio.StreamWriter | None = None
    reader: asyncio.StreamReader | None = None
    transport: asyncio.DatagramTransport | None = None
    what = f"{kind} port {port}"
    try:
        async with asyncio.timeout(timeout_s):
            if kind == "udp":
                try:
                    transport, _ = await loop.create_datagram_endpoint(
                        lambda: p, local_addr=("0.0.0.0", port)
                    )
                except OSError as exc:
                    raise UsageError(f"{what}: cannot listen there: {exc}") from None

                def send_udp(data: bytes) -> None:
                    if p.reply_to is not None and transport is not None:
                        transport.sendto(data, p.reply_to)

                send = send_udp
            else:
                while reader is None:
                    if not alive():
                        raise _Exited
                    try:
                        reader, writer = await asyncio.open_connection("127.0.0.1", port)
                    except OSError:
                        await asyncio.sleep(0.25)
                assert writer is not None
                send = writer.write
            next_ask = 0.0
            while not p.result.ready(until):
                if not alive():
                    raise _Exited
                now = loop.time()
                if now >= next_ask:
                    next_ask = now + 1.0
                    for data in p.requests():
                        send(data)
                if reader is not None:
                    with contextlib.suppress(TimeoutError):
                        async with asyncio.timeout(0.2):
                            chunk = await reader.read(65536)
                            if not chunk:
                                raise PeerError(f"{what}: the autopilot closed the connection")
                            p.feed(chunk)
                else:
                    await asyncio.sleep(0.1)
    except TimeoutError:
        raise WaitTimeout(
            f"{what}: not ready within {timeout_s:g} s; no {p.result.missing(until)}"
        ) from None
    finally:
        if transport is not None:
            transport.close()
        if writer is not None:
            writer.close()
            with contextlib.suppress(OSError):
                await writer.wait_closed()
    return p.result


# ---------------------------------------------------------------------------------------- fleet


def child_preexec(nice: int = 0) -> Callable[[], None] | None:
    """The preexec_fn of a child of ours: pdeathsig_preexec's, and ``nice`` added to its
    niceness (a lower priority; any user may lower their own)."""
    death = pdeathsig_preexec()
    if nice == 0:
        return death

    def preexec() -> None:
        if death is not None:
            death()
        os.nice(nice)

    return preexec


def pdeathsig_preexec() -> Callable[[], None] | None:
    """A preexec_fn asking the kernel to SIGTERM the child when its parent dies (Linux);
    a child whose parent is already gone by then (the race before prctl) exits at once."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        prctl = libc.prctl
    except (OSError, AttributeError):
        return None
    parent = os.getpid()

    def set_pdeathsig() -> None:
        prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG
        if os.getppid() != parent:
            os._exit(1)

    return set_pdeathsig


_LIVE_GROUPS: set[int] = set()  # process groups of running instances, for the atexit hook


@atexit.register
def _kill_leftovers() -> None:
    for pgid in list(_LIVE_GROUPS):
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(pgid, signal.SIGKILL)
    _LIVE_GROUPS.clear()


class SitlFleet:
    """The running SITL instances of one run: ``async with SitlFleet(specs) as fleet``.

    Entering starts every instance (each in a fresh working directory, its own session, output
    to ``sitl.log``), then waits (``wait_ready``) until each says its position. Leaving stops
    every instance: SIGTERM to its process group, SIGKILL after ``grace_s``. Not re-entrant.
    """

    def __init__(self, specs: Sequence[InstanceSpec], *, grace_s: float = 5.0) -> None:
        self.specs = list(specs)
        self.grace_s = grace_s
        self.procs: dict[int, asyncio.subprocess.Process] = {}
        self.results: dict[str, ProbeResult] = {}
        self._entered = False

    @property
    def connect_urls(self) -> dict[str, str]:
        return {s.vehicle_id: s.connect_url for s in self.specs}

    async def __aenter__(self) -> SitlFleet:
        if self._entered:
            raise RuntimeError("SitlFleet is not re-entrant")
        self._entered = True
        try:
            await self._start_all()
        except BaseException:
            await self.stop()
            raise
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    async def _start_all(self) -> None:
        for spec in self.specs:
            busy = ports_in_use(spec)
            if busy:
                raise UsageError(
                    f"{spec.name}: {', '.join(busy)} already in use (another SITL instance "
                    f"{spec.instance}?); choose another --sitl-instance-base"
                )
        if self.specs and self.specs[0].kind == "arducopter":
            await _sleep_until_second(_start_time(self.specs))
        for spec in self.specs[:1]:
            if spec.kind == "px4":
                link_px4_commands(spec.binary, Path(spec.argv[0]).parent)
        preexec = pdeathsig_preexec()
        env_base = {k: v for k, v in os.environ.items() if k != "PX4_SIM_SPEED_FACTOR"}
        for spec in self.specs:
            spec.workdir.mkdir(parents=True, exist_ok=True)
            (spec.workdir / "cmdline").write_text(
                " ".join(f"{k}={shlex.quote(v)}" for k, v in spec.env.items())
                + (" " if spec.env else "")
                + shlex.join(spec.argv)
                + "\n"
            )
            logf: IO[bytes] = spec.log_path.open("wb")
            try:
                proc = await asyncio.create_subprocess_exec(
                    *spec.argv,
                    cwd=spec.workdir,
                    env={**env_base, **spec.env},
                    stdin=asyncio.subprocess.DEVNULL,
                    stdout=logf,
                    stderr=asyncio.subprocess.STDOUT,
                    start_new_session=True,
                    preexec_fn=preexec,
                )
            finally:
                logf.close()
            self.procs[spec.instance] = proc
            _LIVE_GROUPS.add(proc.pid)
            (spec.workdir / "pid").write_text(f"{proc.pid}\n")
            log.info("%s: pid %d, home %s, dir %s", spec.name, proc.pid, spec.home.ardupilot,
                     spec.workdir)  # fmt: skip

    async def wait_ready(
        self, *, until: Readiness = "armable", timeout_s: float = 120.0
    ) -> dict[str, ProbeResult]:
        """Probe every instance until ``until`` holds for each (all in parallel).

        Raises WaitTimeout naming the instance and what never came, or PeerError when an
        instance exits first (with the tail of its log).
        """
        try:
            async with asyncio.TaskGroup() as tg:
                tasks = {s.vehicle_id: tg.create_task(self._ready(s, until, timeout_s))
                         for s in self.specs}  # fmt: skip
        except BaseExceptionGroup as eg:
            raise eg.exceptions[0] from None
        self.results = {vid: t.result() for vid, t in tasks.items()}
        return self.results

    async def _ready(self, spec: InstanceSpec, until: Readiness, timeout_s: float) -> ProbeResult:
        proc = self.procs[spec.instance]
        try:
            return await probe(
                *spec.probe, until=until, timeout_s=timeout_s,
                alive=lambda: proc.returncode is None,
            )  # fmt: skip
        except WaitTimeout as exc:
            raise WaitTimeout(f"{spec.name}: {exc} (see {spec.log_path})") from None
        except _Exited:
            raise PeerError(
                f"{spec.name} exited with status {proc.returncode} before it was ready "
                f"(see {spec.log_path}): {_tail(spec.log_path)}"
            ) from None

    def running(self) -> list[int]:
        """PIDs of the instances still running."""
        return [p.pid for p in self.procs.values() if p.returncode is None]

    async def stop(self) -> None:
        """SIGTERM every instance's process group, SIGKILL what is left after ``grace_s``."""
        procs = list(self.procs.values())
        for p in procs:
            _signal_group(p, signal.SIGTERM)
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(self.grace_s):
                await asyncio.gather(*(p.wait() for p in procs))
        for p in procs:
            if p.returncode is None:
                log.warning("SITL pid %d ignored SIGTERM for %g s: SIGKILL", p.pid, self.grace_s)
                _signal_group(p, signal.SIGKILL)
        await asyncio.gather(*(p.wait() for p in procs))
        for p in procs:
            _LIVE_GROUPS.discard(p.pid)
        for spec in self.specs:
            if spec.instance in self.procs:
                (spec.workdir / "pid").unlink(missing_ok=True)  # a stale pid would mislead


def _signal_group(proc: asyncio.subprocess.Process, sig: int) -> None:
    if proc.returncode is None:  # not reaped yet: the pid (and its group) is still ours
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, sig)


def _start_time(specs: Sequence[InstanceSpec]) -> int:
    argv = specs[0].argv
    return int(argv[argv.index("--start-time") + 1])


async def _sleep_until_second(t_unix: int) -> None:
    """Sleep until the UNIX second ``t_unix`` has begun (instances start right after it)."""
    delay = t_unix - time.time()
    if delay > 0:
        await asyncio.sleep(delay)


def next_start_second() -> int:
    """The next whole UNIX second: every ArduCopter instance's ``--start-time``."""
    return int(time.time()) + 1


def _tail(path: Path, lines: int = 5) -> str:
    try:
        text = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return "(no log)"
    return " | ".join(text[-lines:]) or "(empty log)"
