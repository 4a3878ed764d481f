"""Preflight: what each autopilot reports before a flight, judged against the mission (never arms).

``probe`` (I/O) connects to one autopilot over the pymavlink link, asks for what it does not
stream by itself (AUTOPILOT_VERSION, GPS_RAW_INT, EKF_STATUS_REPORT, BATTERY_STATUS, HOME),
listens for ``sample_s``, reads the limit and fence parameters and downloads the fence items
(mission protocol); it returns a ``Probe``.
``evaluate`` (pure) turns a ``Probe`` into one ``Check`` per item, each ``ok``, ``warn`` or
``fail`` with the reason; a vehicle passes when none fails.

What fails (the thresholds are the autopilots' own pre-arm rules where they have one):

- no HEARTBEAT, or another autopilot than the fleet file names; the vehicle already armed;
- GPS below a 3-D fix or below ``min_satellites`` (PX4 EKF2_REQ_NSATS: 6);
- ArduPilot: EKF_STATUS_REPORT without attitude, velocity and absolute position, or a variance
  at or above 0.8 (FS_EKF_THRESH); PX4: SYS_STATUS AHRS or pre-arm health bit not set;
- battery below ``min_battery_pct``;
- home farther than the mission's ``tolerances.start_m`` from the vehicle's ``start_m``;
- with a MAVLink signing key: frames from the autopilot that are not signed;
- the vehicle's UNIX clock (SYSTEM_TIME) more than ``max_clock_offset_s`` off this machine's;
- link round trip above ``max_rtt_s`` or more than ``max_loss`` of the frames missing.

Autopilot limits below the mission's, a fence that is off while the mission has one, and fence
items on the autopilot other than the mission's polygon (the companion keeps them and adds only
its cylinder, companion.mavlink.fence) are warnings: the companion flies within the tighter
limit and uploads the fence itself.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.errors import CommandRejected, PeerError, UsageError, WaitTimeout
from companion.fly.frames import geodetic_to_mission
from companion.mavlink.fence import box_corners_deg, same_polygon
from companion.mavlink.limits import PARAMS as LIMIT_PARAMS
from companion.mavlink.mission_protocol import FENCE, MissionItem
from companion.mavlink.types import GeoPoint
from companion.mavlink.url import parse_link_url
from companion.mission import Mission

Level = Literal["ok", "warn", "fail"]

#: per flavour: the parameters that say whether the autopilot's own geofence is on
FENCE_STATE_PARAMS: dict[str, tuple[str, ...]] = {
    "ardupilot": ("FENCE_ENABLE", "FENCE_ACTION"),
    "px4": ("GF_ACTION", "GF_MAX_HOR_DIST", "GF_MAX_VER_DIST"),
}
#: ArduPilot's EKF must estimate all of these before arming (AP_NavEKF3 pre-arm)
EKF_NEEDED = (
    mavlink.EKF_ATTITUDE
    | mavlink.EKF_VELOCITY_HORIZ
    | mavlink.EKF_VELOCITY_VERT
    | mavlink.EKF_POS_HORIZ_ABS
    | mavlink.EKF_POS_VERT_ABS
)
EKF_VARIANCE_MAX = 0.8  # ArduCopter FS_EKF_THRESH default
_WATCHED = ("AUTOPILOT_VERSION", "GPS_RAW_INT", "EKF_STATUS_REPORT", "SYS_STATUS",
            "BATTERY_STATUS")  # fmt: skip
_FW_TYPES = {0: "dev", 64: "alpha", 128: "beta", 192: "rc", 255: ""}


@dataclass(frozen=True, slots=True)
class Thresholds:
    """Where a reading stops passing (module docstring)."""

    min_satellites: int = 6
    min_battery_pct: float = 50.0
    max_clock_offset_s: float = 2.0  # the companions' future_slack_s: beyond it states are refused
    max_rtt_s: float = 0.5
    max_loss: float = 0.05


@dataclass(frozen=True, slots=True)
class Probe:
    """What one autopilot reported during the probe (None: it did not say)."""

    vehicle_id: str
    connect: str
    error: str | None = None  # the connection failed: nothing else is known
    autopilot: str | None = None  # flavour from HEARTBEAT: px4 / ardupilot
    sysid: int = 0
    firmware: str | None = None  # from AUTOPILOT_VERSION.flight_sw_version
    armed: bool = False
    gps_fix: int | None = None  # GPS_RAW_INT.fix_type (3 = 3-D)
    satellites: int | None = None
    ekf_flags: int | None = None  # ArduPilot EKF_STATUS_REPORT.flags
    ekf_variance: float | None = None  # the largest of its variances
    ahrs_ok: bool | None = None  # SYS_STATUS AHRS health
    prearm_ok: bool | None = None
    origin_set: bool = False
    battery_pct: float | None = None
    battery_v: float | None = None
    home: GeoPoint | None = None
    limits: dict[str, float | None] = field(default_factory=dict)  # limits.PARAMS keys, SI
    fence: dict[str, float | None] = field(default_factory=dict)  # FENCE_STATE_PARAMS
    fence_items: list[MissionItem] | None = None  # what it holds; None: not readable
    signing_key: bool = False  # this side signs and verifies
    signed_rx: int = 0
    clock_offset_s: float | None = None  # vehicle UNIX time - ours [s]
    rtt_s: float | None = None
    frames: int = 0
    gaps: int = 0


@dataclass(frozen=True, slots=True)
class Check:
    item: str
    level: Level
    value: str
    why: str = ""


def firmware_version(flight_sw_version: int) -> str:
    """MAVLink's packed major.minor.patch and release type, e.g. ``4.5.7`` or ``1.15.0-dev``."""
    v = flight_sw_version
    kind = _FW_TYPES.get(v & 0xFF, f"type{v & 0xFF}")
    text = f"{(v >> 24) & 0xFF}.{(v >> 16) & 0xFF}.{(v >> 8) & 0xFF}"
    return f"{text}-{kind}" if kind else text


def passed(checks: list[Check]) -> bool:
    return all(c.level != "fail" for c in checks)


def evaluate(
    probe: Probe,
    mission: Mission,
    *,
    expected_autopilot: str | None = None,
    thresholds: Thresholds = Thresholds(),
) -> list[Check]:
    """One ``Check`` per item (module docstring), in table order."""
    if probe.error is not None:
        return [Check("link", "fail", "no autopilot", probe.error)]
    th = thresholds
    out: list[Check] = []
    ap = f"{probe.autopilot} {probe.firmware or '?'} (sysid {probe.sysid})"
    if expected_autopilot is not None and probe.autopilot != expected_autopilot:
        why = f"the autopilot is {probe.autopilot}, the fleet file says {expected_autopilot}"
        out.append(Check("autopilot", "fail", ap, why))
    elif probe.firmware is None:
        out.append(Check("autopilot", "warn", ap, "no AUTOPILOT_VERSION"))
    else:
        out.append(Check("autopilot", "ok", ap))
    if probe.armed:
        out.append(Check("armed", "fail", "armed", "already armed before preflight"))
    out.append(_gps(probe, th))
    out.append(_ekf(probe))
    out.append(_battery(probe, th))
    out.append(_home(probe, mission))
    out.append(_limits(probe, mission))
    out.append(_fence(probe, mission))
    out.append(_signing(probe))
    out.append(_clock(probe, th))
    out.append(_link(probe, th))
    return out


def _gps(p: Probe, th: Thresholds) -> Check:
    if p.gps_fix is None:
        return Check("gps", "fail", "-", "no GPS_RAW_INT")
    value = f"fix {p.gps_fix}, {p.satellites} sats"
    if p.gps_fix < mavlink.GPS_FIX_TYPE_3D_FIX:
        return Check("gps", "fail", value, "expected a 3-D fix (fix_type >= 3)")
    if p.satellites is None or p.satellites == 255 or p.satellites < th.min_satellites:
        return Check("gps", "fail", value, f"expected at least {th.min_satellites} satellites")
    return Check("gps", "ok", value)


def _ekf(p: Probe) -> Check:
    if p.autopilot == "ardupilot":
        if p.ekf_flags is None:
            return Check("ekf", "fail", "-", "no EKF_STATUS_REPORT")
        value = f"flags 0x{p.ekf_flags:x}, variance {p.ekf_variance or 0.0:.2f}"
        missing = EKF_NEEDED & ~p.ekf_flags
        if missing:
            names = [e.name.removeprefix("EKF_") for k, e in mavlink.enums["EKF_STATUS_FLAGS"]
                     .items() if k & missing and k != 0]  # fmt: skip
            return Check("ekf", "fail", value, f"no estimate of {', '.join(names)}")
        if p.ekf_variance is not None and p.ekf_variance >= EKF_VARIANCE_MAX:
            return Check("ekf", "fail", value, f"a variance at or above {EKF_VARIANCE_MAX}")
        return Check("ekf", "ok", value)
    value = f"ahrs {'ok' if p.ahrs_ok else 'bad'}, pre-arm {'ok' if p.prearm_ok else 'bad'}"
    if p.ahrs_ok is None:
        return Check("ekf", "fail", "-", "no SYS_STATUS")
    if not p.ahrs_ok or not p.prearm_ok:
        return Check("ekf", "fail", value, "SYS_STATUS health: estimator or pre-arm failing")
    if not p.origin_set:
        return Check("ekf", "fail", value, "no EKF origin (GPS_GLOBAL_ORIGIN)")
    return Check("ekf", "ok", value)


def _battery(p: Probe, th: Thresholds) -> Check:
    if p.battery_pct is None:
        return Check("battery", "warn", "-", "no remaining charge reported")
    value = f"{p.battery_pct:.0f} %" + (f", {p.battery_v:.1f} V" if p.battery_v else "")
    if p.battery_pct < th.min_battery_pct:
        return Check("battery", "fail", value, f"below {th.min_battery_pct:g} %")
    return Check("battery", "ok", value)


def _home(p: Probe, mission: Mission) -> Check:
    if p.home is None:
        return Check("home", "fail", "-", "no HOME_POSITION")
    o = mission.origin
    enu = geodetic_to_mission(p.home, GeoPoint(o.lat_deg, o.lon_deg, o.alt_m))
    start = next(v.start_m for v in mission.vehicles if v.id == p.vehicle_id)
    dist = float(np.hypot(enu[0] - start[0], enu[1] - start[1]))
    tol = mission.tolerances.start_m
    value = f"{dist:.1f} m from start"
    if dist > tol:
        return Check("home", "fail", value, f"home {dist:.1f} m from start_m (tolerance {tol:g} m)")
    return Check("home", "ok", value)


def _limits(p: Probe, mission: Mission) -> Check:
    lim = mission.limits
    wanted = {"v_xy_m_s": lim.v_max_m_s, "climb_m_s": lim.climb_m_s,
              "descent_m_s": lim.descent_m_s, "a_xy_m_s2": lim.a_max_m_s2}  # fmt: skip
    names = LIMIT_PARAMS.get(p.autopilot or "", {})
    low, unread = [], []
    for key, want in wanted.items():
        have = p.limits.get(key)
        if have is None:
            unread.append(names[key][0] if key in names else key)
        elif have < want - 1e-6:
            low.append(f"{names[key][0]} {have:g} < {want:g}")
    if low:
        return Check("limits", "warn", "; ".join(low), "the companion flies within the lower")
    if unread:
        return Check("limits", "warn", "unread", f"cannot read {', '.join(unread)}")
    return Check("limits", "ok", "at or above the mission's")


def _fence(p: Probe, mission: Mission) -> Check:
    names = FENCE_STATE_PARAMS.get(p.autopilot or "", ())
    if not names or all(p.fence.get(n) is None for n in names):
        level: Level = "warn" if mission.limits.geofence is not None else "ok"
        return Check("fence", level, "unknown", "fence parameters not readable")
    value = ", ".join(f"{n}={p.fence[n]:g}" for n in names if p.fence.get(n) is not None)
    if p.autopilot == "ardupilot":
        on = bool(p.fence.get("FENCE_ENABLE"))
    else:
        on = (p.fence.get("GF_ACTION") or 0) > 0 and (
            (p.fence.get("GF_MAX_HOR_DIST") or 0) > 0 or (p.fence.get("GF_MAX_VER_DIST") or 0) > 0
        )
    items, theirs = _fence_items(p, mission)
    value = f"{value}; {items}"
    if mission.limits.geofence is not None and not on:
        return Check("fence", "warn", value, "off on the autopilot (the companion uploads it)")
    if theirs:
        why = "kept: the companion adds its cylinder, not the mission's polygon"
        return Check("fence", "warn", value, why)
    return Check("fence", "ok", value)


def _fence_items(p: Probe, mission: Mission) -> tuple[str, bool]:
    """What the fence items say, and whether they are others than the mission's polygon
    while the mission has a geofence (the companion then keeps them: no polygon of its own)."""
    items = p.fence_items
    if items is None:
        return "fence items not readable", False
    if not items:
        return "no fence items", False
    fence = mission.limits.geofence
    if fence is not None and same_polygon(items, box_corners_deg(fence, mission.origin)):
        return "the mission's polygon (left by an earlier run)", False
    return f"{len(items)} fence items of its own", fence is not None


def _signing(p: Probe) -> Check:
    if p.signing_key:
        if p.frames and p.signed_rx < p.frames:
            return Check("signing", "fail", f"{p.signed_rx}/{p.frames} signed",
                         "the autopilot sends unsigned frames")  # fmt: skip
        return Check("signing", "ok", "on, verified")
    if p.signed_rx:
        return Check("signing", "warn", "autopilot signs", "no --signing-key here")
    return Check("signing", "ok", "off")


def _clock(p: Probe, th: Thresholds) -> Check:
    if p.clock_offset_s is None:
        return Check("clock", "warn", "-", "no SYSTEM_TIME with a UNIX time")
    value = f"{p.clock_offset_s:+.3f} s"
    if abs(p.clock_offset_s) > th.max_clock_offset_s:
        return Check("clock", "fail", value,
                     f"vehicle UNIX time more than {th.max_clock_offset_s:g} s off")  # fmt: skip
    return Check("clock", "ok", value)


def _link(p: Probe, th: Thresholds) -> Check:
    total = p.frames + p.gaps
    loss = p.gaps / total if total else 1.0
    rtt = f"{p.rtt_s * 1000:.0f} ms" if p.rtt_s is not None else "? ms"
    value = f"rtt {rtt}, loss {100 * loss:.1f} % of {total}"
    if not total:
        return Check("link", "fail", value, "no frames")
    if loss > th.max_loss:
        return Check("link", "fail", value, f"more than {100 * th.max_loss:g} % of frames lost")
    if p.rtt_s is None:
        return Check("link", "warn", value, "no TIMESYNC answer")
    if p.rtt_s > th.max_rtt_s:
        return Check("link", "fail", value, f"round trip above {th.max_rtt_s * 1000:g} ms")
    return Check("link", "ok", value)


# -- the probe (I/O) -----------------------------------------------------------------------


async def probe(
    vehicle_id: str,
    connect: str,
    *,
    connect_timeout_s: float = 30.0,
    sample_s: float = 3.0,
    signing_key: bytes | None = None,
) -> Probe:
    """Connect to ``connect``, ask, listen ``sample_s``, read parameters; never arms.

    Bounded: at most ``connect_timeout_s`` + ``sample_s`` + the parameter reads (each 4 s at
    most, all at once). A failure to connect is a ``Probe`` with ``error``, not an exception.
    """
    from companion.mavlink.link import MavlinkLink

    url = parse_link_url(connect)
    async with MavlinkLink(url, name=vehicle_id, signing_key=signing_key) as link:
        link.watch(*_WATCHED)
        try:
            await link.wait_connected(connect_timeout_s)
        except WaitTimeout as exc:
            if link.sysid == 0:
                return Probe(vehicle_id, connect, error=str(exc))
        await _ask(link)
        await asyncio.sleep(sample_s)
        quality = link.quality()  # since connecting: the sample window and the asking
        limits, fence = await _params(link)
        items = await _download_fence(link)
        probe = _snapshot(
            link, vehicle_id, connect, quality, limits, fence, signing_key is not None
        )
        return dataclasses.replace(probe, fence_items=items)


async def _download_fence(link: Any) -> list[MissionItem] | None:
    """The fence items the autopilot holds (None when it does not say: silence, refusal)."""
    channel = link.mission_protocol()
    if channel is None:
        return None
    try:
        items: list[MissionItem] = await channel.download(FENCE)
    except (CommandRejected, WaitTimeout):
        return None
    return items


async def _ask(link: Any) -> None:
    """The messages preflight needs and the companion's stream set lacks."""
    rates = {mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 2.0, mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0}
    if link.flavour.name == "ardupilot":
        rates[mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT] = 2.0
    for msg_id, hz in rates.items():
        with contextlib.suppress(CommandRejected, WaitTimeout):
            await link.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)
    for msg_id in (mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, mavlink.MAVLINK_MSG_ID_HOME_POSITION):
        with contextlib.suppress(CommandRejected, WaitTimeout):
            await link.command(mavlink.MAV_CMD_REQUEST_MESSAGE, msg_id)


async def _params(link: Any) -> tuple[dict[str, float | None], dict[str, float | None]]:
    """The limit parameters (SI, limits.PARAMS keys) and the fence's, read all at once."""
    flavour = link.flavour.name

    async def read(name: str) -> float | None:
        try:
            return float(await link.get_param(name))
        except (CommandRejected, WaitTimeout):
            return None

    lim_specs = LIMIT_PARAMS[flavour]
    fence_names = FENCE_STATE_PARAMS[flavour]
    names = [n for n, _ in lim_specs.values()] + list(fence_names)
    values = await asyncio.gather(*(read(n) for n in names))
    got = dict(zip(names, values, strict=True))
    limits = {
        key: (None if got[name] is None else got[name] * scale)  # type: ignore[operator]
        for key, (name, scale) in lim_specs.items()
    }
    return limits, {n: got[n] for n in fence_names}


def _snapshot(
    link: Any,
    vehicle_id: str,
    connect: str,
    quality: dict[str, int],
    limits: dict[str, float | None],
    fence: dict[str, float | None],
    signing: bool,
) -> Probe:
    gps, ekf = link.latest("GPS_RAW_INT"), link.latest("EKF_STATUS_REPORT")
    sys_status, batt = link.latest("SYS_STATUS"), link.latest("BATTERY_STATUS")
    version = link.latest("AUTOPILOT_VERSION")
    st = link.status()
    health = sys_status.onboard_control_sensors_health if sys_status is not None else 0
    pct: float | None = None
    if batt is not None and batt.battery_remaining >= 0:
        pct = float(batt.battery_remaining)
    elif sys_status is not None and sys_status.battery_remaining >= 0:
        pct = float(sys_status.battery_remaining)
    volts = None
    if sys_status is not None and sys_status.voltage_battery not in (0, 0xFFFF):
        volts = sys_status.voltage_battery / 1000.0
    variance = None
    if ekf is not None:
        variance = max(ekf.velocity_variance, ekf.pos_horiz_variance, ekf.pos_vert_variance,
                       ekf.compass_variance)  # fmt: skip
    return Probe(
        vehicle_id,
        connect,
        autopilot=link.flavour.name,
        sysid=link.sysid,
        firmware=firmware_version(version.flight_sw_version) if version is not None else None,
        armed=bool(st and st.armed),
        gps_fix=gps.fix_type if gps is not None else None,
        satellites=gps.satellites_visible if gps is not None else None,
        ekf_flags=ekf.flags if ekf is not None else None,
        ekf_variance=variance,
        ahrs_ok=bool(health & mavlink.MAV_SYS_STATUS_AHRS) if sys_status is not None else None,
        prearm_ok=st.prearm_ok if st is not None else None,
        origin_set=link.origin() is not None,
        battery_pct=pct,
        battery_v=volts,
        home=link.home(),
        limits=limits,
        fence=fence,
        signing_key=signing,
        signed_rx=quality["signed_rx"],
        clock_offset_s=_clock_offset(link),
        rtt_s=link.round_trip_s(),
        frames=quality["seq_rx"],
        gaps=quality["seq_gaps"],
    )


def _clock_offset(link: Any) -> float | None:
    """The vehicle's UNIX time (SYSTEM_TIME) minus this machine's at the newest position [s]."""
    umb, kin = link.unix_minus_boot_s(), link.kinematics()
    if umb is None or kin is None:
        return None
    ours = time.time() - (time.perf_counter() - kin.rx_perf_s)
    return float(umb + kin.time_boot_s - ours)


async def probe_all(targets: dict[str, str], *, budget_s: float, **kwargs: Any) -> dict[str, Probe]:
    """``probe`` every (vehicle id -> connection) at once, all within ``budget_s``."""
    if not math.isfinite(budget_s) or budget_s <= 0:
        raise UsageError(f"preflight budget: expected a positive time (got {budget_s})")
    out: dict[str, Probe] = {}

    async def one(vid: str, url: str) -> None:
        try:
            async with asyncio.timeout(budget_s):
                out[vid] = await probe(vid, url, **kwargs)
        except TimeoutError:
            out[vid] = Probe(vid, url, error=f"no answer within the {budget_s:g} s budget")
        except OSError as exc:
            out[vid] = Probe(vid, url, error=f"cannot open {url} ({exc.strerror or exc})")
        except (PeerError, UsageError) as exc:  # TCP refused, a serial device not there
            out[vid] = Probe(vid, url, error=str(exc))

    async with asyncio.TaskGroup() as tg:
        for vid, url in targets.items():
            tg.create_task(one(vid, url))
    return {vid: out[vid] for vid in targets}
