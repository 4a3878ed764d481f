"""Command line and mission file -> ``Config`` (validated once, here; errors are one line)."""

from __future__ import annotations

import argparse
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pymavlink.dialects.v20 import ardupilotmega as mav

from .errors import ConfigError
from .faults import FaultConfig
from .geo import Geodetic
from .physics import F64

PROG_ENV = "SIM_BRIDGE_PROG"  # the command name in usage lines (`iapf emulate` sets it)
DEFAULT_ORIGIN = Geodetic(47.397742, 8.545594, 488.0)  # PX4 SITL's default home
_ID = re.compile(r"^[A-Za-z0-9_-]{1,32}$")


@dataclass(frozen=True)
class Config:
    autopilot: str
    ids: tuple[str, ...]
    starts_enu_m: F64  # (N, 3) boot points in the world ENU frame (z ignored) [m]
    world: Geodetic
    base_port: int = 14540
    gcs_port: int | None = None
    #: MAVLink 2 signing key (32 bytes): start provisioned, as if SETUP_SIGNING had been sent
    signing_key: bytes | None = None
    #: per vehicle (by index) a key of its own, instead of ``signing_key`` (missing: that one)
    vehicle_signing_keys: tuple[bytes | None, ...] = ()
    speedup: float = 1.0
    seed: int = 0
    faults: FaultConfig = FaultConfig()
    physics_hz: float = 250.0
    control_hz: float = 50.0
    lag_s: float = 0.25
    takeoff_short_m: float = 0.0  # the take-off levels off this far below its height [m]
    boot_s: float = 3.0
    offboard_warmup_s: float = 0.0
    origin_offset_m: float = 4.0
    stats_s: float = 0.0
    #: "ideal" (point mass behind a first-order velocity loop, everything exact) or "firmware"
    #: (the autopilot's position controller, estimator error, boot sequence, STATUSTEXT)
    fidelity: str = "firmware"
    #: EKF origin set at this simulated time [s] (NaN: at ``boot_s``)
    ekf_origin_s: float = math.nan
    #: added to each vehicle's SYSTEM_TIME (index i; missing entries 0) [s]
    clock_offsets_s: tuple[float, ...] = ()
    #: ArduCopter SITL-like TCP servers on 127.0.0.1:tcp_base_port + 10 i (None: off)
    tcp_base_port: int | None = None
    #: run in lockstep with the controllers that answer each step (``sim_bridge.lockstep``);
    #: ``speedup`` is then a ceiling (inf: as fast as they answer)
    lockstep: bool = False
    #: a lockstep member that has not answered within this many wall seconds is dropped
    lockstep_wait_s: float = 2.0
    #: write the run's counters (clock, lockstep, traffic) as JSON here at exit (None: not)
    stats_out: Path | None = None
    truth_out: Path | None = None

    @property
    def firmware(self) -> bool:
        return self.fidelity == "firmware"

    @property
    def n(self) -> int:
        return len(self.ids)


def _origin(text: str) -> Geodetic:
    parts = text.split(",")
    try:
        lat, lon, alt = (float(p) for p in parts)
    except ValueError:
        raise ConfigError(
            f"--origin: expected LAT,LON,ALT in degrees and metres (got {text!r})"
        ) from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180 and math.isfinite(alt)):
        raise ConfigError(f"--origin: latitude/longitude out of range (got {text!r})")
    return Geodetic(lat, lon, alt)


def _number(doc: dict[str, Any], key: str, where: str) -> float:
    value = doc.get(key)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{where}.{key}: expected a number (got {value!r})")
    return float(value)


def _signing_key(path: Path) -> bytes:
    """A 32-byte key from a file of 32 raw bytes or 64 hex digits."""
    try:
        data = path.read_bytes()[:256]
    except OSError as exc:
        raise ConfigError(f"--signing-key {path}: cannot read ({exc.strerror})") from None
    if len(data) == 32:
        return data
    try:
        key = bytes.fromhex(data.decode("ascii").strip())
    except (UnicodeDecodeError, ValueError):
        key = b""
    if len(key) != 32:
        raise ConfigError(f"--signing-key {path}: expected 32 bytes or 64 hex digits")
    return key


def _signing_keys(
    given: list[str], ids: tuple[str, ...]
) -> tuple[bytes | None, tuple[bytes | None, ...]]:
    """``--signing-key [ID=]FILE`` options: the key of every vehicle without its own, and each
    vehicle's own key by index (None: the common one)."""
    common: bytes | None = None
    own: dict[str, bytes] = {}
    for text in given:
        vid, sep, rest = text.partition("=")
        if sep and _ID.match(vid) and not Path(text).exists():
            if vid not in ids:
                raise ConfigError(
                    f"--signing-key {text}: no vehicle {vid!r} (vehicles: {', '.join(ids)})"
                )
            if vid in own:
                raise ConfigError(f"--signing-key {text}: vehicle {vid} has a key already")
            own[vid] = _signing_key(Path(rest))
        elif common is not None:
            raise ConfigError(f"--signing-key {text}: one key for every vehicle was given already")
        else:
            common = _signing_key(Path(text))
    return common, tuple(own.get(vid) for vid in ids) if own else ()


# A mission file is hostile input (the companion's reader, companion/mission/yamlread.py, has
# the same limits; the two packages meet only on the wire, so this is its own reader).
MAX_FILE_BYTES = 1 << 20
MAX_DEPTH = 64
MAX_NODES = 100_000
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # libyaml when it is built in


def _read_yaml(path: Path) -> Any:
    """The mission file's YAML, refusing what could cost time or memory before it is built:
    files over MAX_FILE_BYTES (not read whole), aliases (an alias bomb grows 9x per level),
    nesting deeper than MAX_DEPTH, more than MAX_NODES values. ConfigError in one line."""
    with path.open("rb") as f:
        data = f.read(MAX_FILE_BYTES + 1)
    if len(data) > MAX_FILE_BYTES:
        raise ConfigError(
            f"{path}: larger than {MAX_FILE_BYTES // 1024} KiB (expected a mission file)"
        )
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not UTF-8 text (expected a mission file)") from None
    depth = nodes = 0
    for event in yaml.parse(text, Loader=_YAML_LOADER):  # events only: nothing is built yet
        mark = event.start_mark
        where = f"{path}: line {mark.line + 1}, column {mark.column + 1}"
        if isinstance(event, yaml.AliasEvent):
            raise ConfigError(f"{where}: YAML aliases (*{event.anchor}) are not allowed")
        if isinstance(event, yaml.ScalarEvent | yaml.CollectionStartEvent):
            nodes += 1
            if nodes > MAX_NODES:
                raise ConfigError(f"{where}: expected at most {MAX_NODES} YAML values")
        if isinstance(event, yaml.CollectionStartEvent):
            depth += 1
            if depth > MAX_DEPTH:
                raise ConfigError(f"{where}: expected at most {MAX_DEPTH} levels of nesting")
        elif isinstance(event, yaml.CollectionEndEvent):
            depth -= 1
    try:
        return yaml.load(text, Loader=_YAML_LOADER)  # noqa: S506 - a safe loader
    except ValueError as exc:  # e.g. an integer of 5000 digits (CPython refuses to convert it)
        raise ConfigError(f"{path}: a value cannot be read ({str(exc)[:80]})") from None


def load_mission(path: Path) -> tuple[Geodetic, tuple[str, ...], F64]:
    """Read only ``origin`` and ``vehicles[*].id/start_m`` of a mission file."""
    try:
        doc = _read_yaml(path)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the mission file ({exc.strerror})") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{path}: not valid YAML{where}") from None
    if not isinstance(doc, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level (got {type(doc).__name__})")
    origin = doc.get("origin")
    if not isinstance(origin, dict):
        raise ConfigError(f"{path}: origin: expected {{lat_deg, lon_deg, alt_m}} (got {origin!r})")
    lat = _number(origin, "lat_deg", f"{path}: origin")
    lon = _number(origin, "lon_deg", f"{path}: origin")
    alt = _number(origin, "alt_m", f"{path}: origin")
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise ConfigError(f"{path}: origin: latitude/longitude out of range (got {lat}, {lon})")
    vehicles = doc.get("vehicles")
    if not isinstance(vehicles, list) or not vehicles:
        raise ConfigError(f"{path}: vehicles: expected a non-empty list (got {vehicles!r})")
    ids: list[str] = []
    starts: list[list[float]] = []
    for k, veh in enumerate(vehicles):
        where = f"{path}: vehicles[{k}]"
        if not isinstance(veh, dict):
            raise ConfigError(f"{where}: expected {{id, start_m}} (got {veh!r})")
        vid = veh.get("id")
        if not isinstance(vid, str) or not _ID.match(vid):
            raise ConfigError(f"{where}.id: expected [A-Za-z0-9_-]{{1,32}} (got {vid!r})")
        if vid in ids:
            raise ConfigError(f"{where}.id: duplicate id {vid!r}")
        start = veh.get("start_m")
        if (
            not isinstance(start, list)
            or len(start) != 3
            or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in start)
            or not all(math.isfinite(float(x)) for x in start)
        ):
            raise ConfigError(f"{where}.start_m: expected [x, y, z] in metres (got {start!r})")
        ids.append(vid)
        starts.append([float(x) for x in start])
    return Geodetic(lat, lon, alt), tuple(ids), np.array(starts, dtype=np.float64)


def _message_names(text: str) -> tuple[str, ...]:
    """``--drop-first``'s MAVLink message names."""
    known = {cls.msgname for cls in mav.mavlink_map.values()}
    out = tuple(t.strip().upper() for t in text.split(","))
    for item in out:
        if item not in known:
            raise ConfigError(f"--drop-first: {item!r} is not a MAVLink message name")
    return out


def _commands(text: str) -> tuple[int, ...]:
    """``--drop-ack``'s MAV_CMD names (with or without MAV_CMD_) or numbers."""
    known = mav.enums["MAV_CMD"]
    by_name = {e.name: k for k, e in known.items()}
    out = []
    for item in (t.strip().upper() for t in text.split(",")):
        cmd = int(item) if item.isdigit() else by_name.get(item, by_name.get(f"MAV_CMD_{item}"))
        if cmd is None or cmd not in known:
            raise ConfigError(f"--drop-ack: {item!r} is not a MAV_CMD name or number")
        out.append(cmd)
    return tuple(out)


def _wind(text: str) -> tuple[float, float]:
    parts = text.split(",")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise ConfigError(f"--wind: expected SPEED[,FROM_DEG] (got {text!r})") from None
    if len(vals) not in (1, 2) or vals[0] < 0 or not all(math.isfinite(v) for v in vals):
        raise ConfigError(f"--wind: expected SPEED[,FROM_DEG] with SPEED >= 0 (got {text!r})")
    return vals[0], vals[1] if len(vals) == 2 else 270.0


class _DefaultsShown(argparse.HelpFormatter):
    """Every option that takes a value says its default, unless its help already does."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if (
            not action.option_strings
            or action.nargs == 0  # a flag
            or action.default is argparse.SUPPRESS
            or "default" in text
        ):
            return text
        default = "none" if action.default is None else action.default
        return f"{text} (default: {default})".lstrip()


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        formatter_class=_DefaultsShown,
        prog=os.environ.get(PROG_ENV, "python -m sim_bridge"),
        description="MAVLink point-mass emulator: N vehicles that speak like PX4 or ArduCopter, "
        "one UDP socket each on 127.0.0.1.",
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("--vehicles", type=int, metavar="N", help="number of vehicles (default 1)")
    src.add_argument(
        "--mission", type=Path, metavar="FILE", help="start vehicles at a mission's start positions"
    )
    p.add_argument(
        "--autopilot", choices=("px4", "ardupilot"), default="px4", help="personality (default px4)"
    )
    p.add_argument(
        "--base-port",
        type=int,
        default=14540,
        help="vehicle i sends to 127.0.0.1:BASE+i (default 14540)",
    )
    p.add_argument(
        "--gcs-port",
        type=int,
        default=None,
        help="also send every vehicle's stream to 127.0.0.1:PORT (e.g. 14550 for QGroundControl)",
    )
    p.add_argument(
        "--speedup",
        type=_speedup,
        default=1.0,
        metavar="X|max",
        help="simulated seconds per wall second (default 1); with --lockstep a ceiling, and "
        "'max' runs as fast as the controllers answer",
    )
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="advance simulated time only when every companion that declared lockstep (a "
        "TIMESYNC stamped with the step's time_boot_ms) has answered the step (docs/emulator.md)",
    )
    p.add_argument(
        "--lockstep-wait-s",
        type=float,
        default=2.0,
        help="wall seconds a lockstep step waits for a silent member before dropping it "
        "(counted; default 2)",
    )
    p.add_argument(
        "--signing-key",
        action="append",
        default=None,
        metavar="[ID=]FILE",
        help="start with MAVLink 2 signing set up with this key (64 hex digits or 32 bytes): "
        "unsigned messages are refused, as by a provisioned PX4 / ArduPilot; ID=FILE gives "
        "vehicle ID a key of its own (repeat the option), a plain FILE every other vehicle",
    )
    p.add_argument(
        "--origin",
        default=None,
        metavar="LAT,LON,ALT",
        help="world origin for --vehicles (default PX4 SITL's 47.397742,8.545594,488)",
    )
    p.add_argument(
        "--spacing",
        type=float,
        default=5.0,
        metavar="M",
        help="--vehicles: metres between vehicles along east (default 5)",
    )
    p.add_argument(
        "--seed", type=int, default=0, help="seed of every random draw (EKF origins, faults)"
    )
    f = p.add_argument_group("faults")
    f.add_argument(
        "--loss",
        type=float,
        default=0.0,
        metavar="P",
        help="drop each datagram with probability P (both ways)",
    )
    f.add_argument("--latency-ms", type=float, default=0.0, help="one-way latency in simulated ms")
    f.add_argument(
        "--jitter-ms", type=float, default=0.0, help="extra uniform latency 0..J simulated ms"
    )
    f.add_argument(
        "--gps-noise-m",
        type=float,
        default=0.0,
        help="white noise on GPS_RAW_INT position (1 sigma, m)",
    )
    f.add_argument(
        "--pos-drift-m",
        type=float,
        default=0.0,
        help="slowly wandering error of reported positions (1 sigma, m)",
    )
    f.add_argument(
        "--wind",
        default=None,
        metavar="SPEED[,FROM_DEG]",
        help="mean wind in m/s, blowing from FROM_DEG (default 270)",
    )
    f.add_argument("--gust-m-s", type=float, default=0.0, help="gust intensity (1 sigma, m/s)")
    f.add_argument(
        "--drop-ack",
        default=None,
        metavar="CMD[,CMD...]",
        help="never send the COMMAND_ACK of these commands (MAV_CMD names or numbers, e.g. "
        "MAV_CMD_NAV_TAKEOFF or 22); the commands are still carried out",
    )
    f.add_argument(
        "--drop-first",
        default=None,
        metavar="MSG[,MSG...]",
        help="do not send each vehicle's first reply of these messages (MAVLink names, e.g. "
        "MISSION_REQUEST_INT,MISSION_ACK): a lost message the peer must retry",
    )
    m = p.add_argument_group("model")
    m.add_argument(
        "--lag-s", type=float, default=0.25, help="velocity-loop time constant (default 0.25 s)"
    )
    m.add_argument(
        "--takeoff-short-m",
        type=float,
        default=0.0,
        metavar="M",
        help="the take-off levels off M below the commanded height, as real autopilots stop "
        "0.1-0.3 m short (default 0)",
    )
    m.add_argument(
        "--physics-hz", type=float, default=250.0, help="physics rate in simulated Hz (>= 250)"
    )
    m.add_argument(
        "--fidelity",
        choices=("ideal", "firmware"),
        default="firmware",
        help="firmware (default): the autopilot's own position controller, estimator error, "
        "boot sequence and STATUSTEXT, as measured on SITL; ideal: an exact point mass",
    )
    m.add_argument(
        "--boot-s",
        type=float,
        default=None,
        help="simulated seconds until the vehicle is armable (default 3; firmware: PX4 10, "
        "ArduCopter 40)",
    )
    m.add_argument(
        "--ekf-origin-s",
        type=float,
        default=None,
        help="simulated seconds until the EKF origin is set and positions are sent (default: "
        "at --boot-s; firmware ArduCopter: 0.45 x boot, i.e. 18 of 40 s)",
    )
    m.add_argument(
        "--clock-offsets-s",
        default=None,
        metavar="S0,S1,...",
        help="seconds added to vehicle i's SYSTEM_TIME clock (missing: 0)",
    )
    m.add_argument(
        "--tcp",
        nargs="?",
        const=5760,
        type=int,
        default=None,
        metavar="BASE",
        help="also serve vehicle i on TCP 127.0.0.1:BASE+10i like ArduCopter SITL's SERIAL0 "
        "(default BASE 5760)",
    )
    m.add_argument(
        "--offboard-warmup-s",
        type=float,
        default=0.0,
        help="PX4: age of the setpoint stream needed before OFFBOARD is accepted "
        "(default 0: a recent setpoint suffices, as in PX4's commander; 1 = the PX4 docs' rule)",
    )
    m.add_argument(
        "--origin-offset-m",
        type=float,
        default=4.0,
        help="distance of each EKF origin from its boot point (default 4 m)",
    )
    p.add_argument(
        "--stats-s",
        type=float,
        default=0.0,
        help="log traffic counters every S wall seconds (0: at exit only)",
    )
    p.add_argument(
        "--stats-out",
        type=Path,
        default=None,
        metavar="FILE",
        help="write the counters (simulated/wall time, lockstep waits and timeouts) as JSON",
    )
    p.add_argument(
        "--truth-out",
        type=Path,
        default=None,
        metavar="FILE",
        help="write every vehicle's true position (10 Hz of simulated time, geodetic) as .npz at "
        "exit: where the vehicles really were, beside the estimates they reported",
    )
    p.add_argument(
        "--log-level",
        default="info",
        choices=("debug", "info", "warning", "error"),
        help="how much the emulator logs to stderr",
    )
    return p


def _check(ok: bool, text: str) -> None:
    if not ok:
        raise ConfigError(text)


def from_args(ns: argparse.Namespace) -> Config:
    """Validate parsed options into a ``Config``; raises ``ConfigError`` with one clear line."""
    _check(
        ns.speedup == math.inf or (math.isfinite(ns.speedup) and 0.01 <= ns.speedup <= 1000),
        f"--speedup: expected 0.01..1000 or max (got {ns.speedup})",
    )
    _check(
        ns.lockstep or math.isfinite(ns.speedup),
        "--speedup max: needs --lockstep (without it simulated time follows the wall clock)",
    )
    _check(
        math.isfinite(ns.lockstep_wait_s) and 0.01 <= ns.lockstep_wait_s <= 60,
        f"--lockstep-wait-s: expected 0.01..60 s (got {ns.lockstep_wait_s})",
    )
    _check(1 <= ns.base_port <= 65535, f"--base-port: expected 1..65535 (got {ns.base_port})")
    if ns.gcs_port is not None:
        _check(1 <= ns.gcs_port <= 65535, f"--gcs-port: expected 1..65535 (got {ns.gcs_port})")
    _check(0.0 <= ns.loss < 1.0, f"--loss: expected a probability 0 <= P < 1 (got {ns.loss})")
    for name in (
        "latency_ms",
        "jitter_ms",
        "gps_noise_m",
        "pos_drift_m",
        "gust_m_s",
        "origin_offset_m",
    ):
        val = getattr(ns, name)
        _check(
            math.isfinite(val) and val >= 0,
            f"--{name.replace('_', '-')}: expected >= 0 (got {val})",
        )
    _check(
        math.isfinite(ns.lag_s) and 0.02 <= ns.lag_s <= 5.0,
        f"--lag-s: expected 0.02..5 s (got {ns.lag_s})",
    )
    _check(
        math.isfinite(ns.takeoff_short_m) and 0.0 <= ns.takeoff_short_m <= 10.0,
        f"--takeoff-short-m: expected 0..10 m (got {ns.takeoff_short_m})",
    )
    _check(
        math.isfinite(ns.physics_hz) and 250 <= ns.physics_hz <= 2000,
        f"--physics-hz: expected 250..2000 (got {ns.physics_hz})",
    )
    _check(
        math.isfinite(ns.offboard_warmup_s) and 0 <= ns.offboard_warmup_s <= 10,
        f"--offboard-warmup-s: expected 0..10 s (got {ns.offboard_warmup_s})",
    )
    _check(
        math.isfinite(ns.stats_s) and ns.stats_s >= 0,
        f"--stats-s: expected >= 0 (got {ns.stats_s})",
    )
    boot_s, origin_s = _boot(ns)
    offsets = _offsets(ns.clock_offsets_s)
    if ns.tcp is not None:
        _check(1 <= ns.tcp <= 65535, f"--tcp: expected a port 1..65535 (got {ns.tcp})")
    if ns.mission is not None:
        if ns.origin is not None:
            raise ConfigError(
                "--origin: not allowed with --mission (the mission file gives the origin)"
            )
        world, ids, starts = load_mission(ns.mission)
    else:
        n = 1 if ns.vehicles is None else ns.vehicles
        _check(1 <= n <= 250, f"--vehicles: expected 1..250 (got {n})")
        _check(
            math.isfinite(ns.spacing) and ns.spacing >= 0,
            f"--spacing: expected >= 0 (got {ns.spacing})",
        )
        world = DEFAULT_ORIGIN if ns.origin is None else _origin(ns.origin)
        ids = tuple(f"v{i}" for i in range(n))
        starts = np.array([[ns.spacing * i, 0.0, 0.0] for i in range(n)], dtype=np.float64)
    _check(len(ids) <= 250, f"vehicles: at most 250 (sysid = index + 1), got {len(ids)}")
    _check(
        len(offsets) <= len(ids),
        f"--clock-offsets-s: {len(offsets)} values for {len(ids)} vehicles",
    )
    if ns.tcp is not None:
        _check(
            ns.tcp + 10 * (len(ids) - 1) + 2 <= 65535,
            f"--tcp: {ns.tcp}+10*{len(ids) - 1} exceeds 65535",
        )
    _check(
        ns.base_port + len(ids) - 1 <= 65535,
        f"--base-port: {ns.base_port}+{len(ids)} vehicles exceeds 65535",
    )
    common_key, vehicle_keys = _signing_keys(ns.signing_key or [], ids)
    wind, wind_dir = _wind(ns.wind) if ns.wind is not None else (0.0, 270.0)
    faults = FaultConfig(
        loss=ns.loss,
        latency_s=ns.latency_ms / 1000.0,
        jitter_s=ns.jitter_ms / 1000.0,
        gps_noise_m=ns.gps_noise_m,
        pos_drift_m=ns.pos_drift_m,
        wind_m_s=wind,
        wind_dir_deg=wind_dir,
        gust_m_s=ns.gust_m_s,
        drop_ack=_commands(ns.drop_ack) if ns.drop_ack else (),
        drop_first=_message_names(ns.drop_first) if ns.drop_first else (),
    )
    return Config(
        autopilot=ns.autopilot,
        ids=ids,
        starts_enu_m=starts,
        world=world,
        base_port=ns.base_port,
        gcs_port=ns.gcs_port,
        signing_key=common_key,
        vehicle_signing_keys=vehicle_keys,
        speedup=ns.speedup,
        seed=ns.seed,
        faults=faults,
        physics_hz=ns.physics_hz,
        lag_s=ns.lag_s,
        takeoff_short_m=ns.takeoff_short_m,
        boot_s=boot_s,
        offboard_warmup_s=ns.offboard_warmup_s,
        origin_offset_m=ns.origin_offset_m,
        stats_s=ns.stats_s,
        fidelity=ns.fidelity,
        ekf_origin_s=origin_s,
        clock_offsets_s=offsets,
        tcp_base_port=ns.tcp,
        lockstep=ns.lockstep,
        lockstep_wait_s=ns.lockstep_wait_s,
        stats_out=ns.stats_out,
        truth_out=ns.truth_out,
    )


#: Simulated boot of the ``firmware`` fidelity (measured on SITL): armable after [s].
FIRMWARE_BOOT_S = {"px4": 10.0, "ardupilot": 40.0}
#: ArduCopter sets its EKF origin at about 18 of its 40 s of boot.
ARDU_ORIGIN_FRACTION = 18.0 / 40.0


def _boot(ns: argparse.Namespace) -> tuple[float, float]:
    """(armable after, EKF origin at) [s] from --boot-s / --ekf-origin-s and the fidelity."""
    firmware = ns.fidelity == "firmware"
    default = FIRMWARE_BOOT_S[ns.autopilot] if firmware else 3.0
    boot = default if ns.boot_s is None else float(ns.boot_s)
    _check(math.isfinite(boot) and 0 <= boot <= 600, f"--boot-s: expected 0..600 s (got {boot})")
    if ns.ekf_origin_s is not None:
        origin = ns.ekf_origin_s
        _check(
            math.isfinite(origin) and 0 <= origin <= boot,
            f"--ekf-origin-s: expected 0..--boot-s ({boot}) s (got {origin})",
        )
    elif firmware and ns.autopilot == "ardupilot":
        origin = boot * ARDU_ORIGIN_FRACTION
    else:
        origin = math.nan
    return boot, origin


def _speedup(text: str) -> float:
    """``--speedup``: a positive number, or ``max`` (inf)."""
    if text.strip().lower() == "max":
        return math.inf
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or max (got {text!r})") from None


def _offsets(text: str | None) -> tuple[float, ...]:
    if text is None:
        return ()
    try:
        vals = tuple(float(p) for p in text.split(","))
    except ValueError:
        raise ConfigError(
            f"--clock-offsets-s: expected S0,S1,... in seconds (got {text!r})"
        ) from None
    if not all(math.isfinite(v) and abs(v) < 1e6 for v in vals):
        raise ConfigError(f"--clock-offsets-s: expected finite seconds (got {text!r})")
    return vals
