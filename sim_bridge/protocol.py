"""MAVLink <-> vehicle translation with PX4 and ArduCopter personalities (pure: messages in, out).

``VehicleLink.handle(msg, now_s, snapshot)`` takes one decoded message addressed to (or broadcast
near) one vehicle, acts on the ``Vehicle`` and returns the messages to send back. Everything the
emulator refuses, ignores or cannot decode is counted in ``Counters``, never raised.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeAlias

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav

from . import telemetry as tm
from .faults import Faults
from .fence_items import FENCE, FenceItems
from .geo import Layout, geodetic_to_ned
from .params import ARDUCOPTER_PARAMS, PX4_PARAMS, Encoding, ParamSpec, decode_value, encode_value
from .physics import F64
from .telemetry import Schedule, Snapshot
from .vehicle import Flavour, Mode, Result, Setpoint, Vehicle

log = logging.getLogger(__name__)
M = mav
Msg: TypeAlias = mav.MAVLink_message

# PX4 custom main modes / AUTO sub modes (px4_custom_mode.h).
PX4_MANUAL, PX4_ALTCTL, PX4_POSCTL, PX4_AUTO, PX4_ACRO, PX4_OFFBOARD, PX4_STABILIZED = (
    1,
    2,
    3,
    4,
    5,
    6,
    7,
)
PX4_AUTO_READY, PX4_AUTO_TAKEOFF, PX4_AUTO_LOITER, PX4_AUTO_MISSION = 1, 2, 3, 4
PX4_AUTO_RTL, PX4_AUTO_LAND = 5, 6

# ArduCopter mode numbers.
AC_STABILIZE, AC_ACRO, AC_ALT_HOLD, AC_AUTO, AC_GUIDED, AC_LOITER, AC_RTL = 0, 1, 2, 3, 4, 5, 6
AC_LAND, AC_POSHOLD, AC_BRAKE, AC_SMART_RTL = 9, 16, 17, 21

FORCE_ARM_MAGIC = (21196.0, 2989.0)

TM_POS = 0x7
TM_VEL = 0x38
TM_ACC = 0x1C0
TM_FORCE = 0x200
TM_YAW = 0x400
TM_YAW_RATE = 0x800

_RESULT = {
    Result.ACCEPTED: M.MAV_RESULT_ACCEPTED,
    Result.DENIED: M.MAV_RESULT_DENIED,
    Result.TEMPORARILY_REJECTED: M.MAV_RESULT_TEMPORARILY_REJECTED,
    Result.FAILED: M.MAV_RESULT_FAILED,
    Result.UNSUPPORTED: M.MAV_RESULT_UNSUPPORTED,
}


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4 custom_mode: main mode in bits 16-23, sub mode in bits 24-31."""
    return (main << 16) | (sub << 24)


class Personality:
    """What distinguishes one autopilot family on the wire."""

    name = ""
    flavour = Flavour.PX4
    autopilot = M.MAV_AUTOPILOT_GENERIC
    params: tuple[ParamSpec, ...] = ()
    encoding = Encoding.BYTEWISE
    default_rates_hz: dict[int, float] = {}
    flight_sw_version = 0
    capabilities = (
        M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
        | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
        | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
        | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
        | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    )

    def mode_report(self, v: Vehicle) -> tuple[int, int]:
        raise NotImplementedError

    def decode_mode(self, custom_mode: int) -> tuple[Mode, int] | None:
        raise NotImplementedError

    def takeoff_height_m(self, v: Vehicle, param7: float, home_alt_m: float) -> float:
        raise NotImplementedError

    def result(self, r: Result) -> int:
        return int(_RESULT[r])

    def follows_throttle(self, custom_mode: int) -> bool:
        """The mode's climb rate follows the throttle stick (``firmware`` fidelity)."""
        return False

    #: vehicle event -> the STATUSTEXTs (severity, text) the autopilot sends for it
    TEXTS: dict[str, tuple[tuple[int, str], ...]] = {}

    def streams_origin(self) -> bool:
        """GPS_GLOBAL_ORIGIN can be streamed with SET_MESSAGE_INTERVAL (``firmware``)."""
        return True


class Px4(Personality):
    name = "px4"
    flavour = Flavour.PX4
    autopilot = M.MAV_AUTOPILOT_PX4
    params = PX4_PARAMS
    encoding = Encoding.BYTEWISE
    default_rates_hz = tm.PX4_DEFAULT_RATES_HZ
    flight_sw_version = (1 << 24) | (14 << 16) | (0 << 8) | 0xFF  # v1.14.0 release
    # PX4 advertises MISSION_INT too: without it MAVSDK refuses any mission transfer locally
    # (INT_MESSAGES_NOT_SUPPORTED) instead of getting the honest empty list / UNSUPPORTED upload.
    capabilities = (
        Personality.capabilities
        | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
        | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    )

    _REPORT = {
        Mode.HOLD: (PX4_AUTO, PX4_AUTO_LOITER),
        Mode.TAKEOFF: (PX4_AUTO, PX4_AUTO_TAKEOFF),
        Mode.LAND: (PX4_AUTO, PX4_AUTO_LAND),
        Mode.RTL: (PX4_AUTO, PX4_AUTO_RTL),
        Mode.OFFBOARD: (PX4_OFFBOARD, 0),
        Mode.MANUAL: (PX4_MANUAL, 0),
        Mode.GUIDED: (PX4_OFFBOARD, 0),
    }

    def mode_report(self, v: Vehicle) -> tuple[int, int]:
        if v.mode_variant is not None:
            custom = v.mode_variant
        else:
            main, sub = self._REPORT[v.mode]
            custom = px4_custom_mode(main, sub)
        main = (custom >> 16) & 0xFF
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if main == PX4_AUTO:
            base |= M.MAV_MODE_FLAG_AUTO_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED
            base |= M.MAV_MODE_FLAG_STABILIZE_ENABLED
        elif main == PX4_OFFBOARD:
            base |= M.MAV_MODE_FLAG_GUIDED_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
        elif main in (PX4_POSCTL, PX4_ALTCTL):
            base |= M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
            base |= M.MAV_MODE_FLAG_GUIDED_ENABLED if main == PX4_POSCTL else 0
        else:
            base |= M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        return base, custom

    def decode_mode(self, custom_mode: int) -> tuple[Mode, int] | None:
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        if main == PX4_AUTO:
            table = {
                PX4_AUTO_TAKEOFF: Mode.TAKEOFF,
                PX4_AUTO_LOITER: Mode.HOLD,
                PX4_AUTO_RTL: Mode.RTL,
                PX4_AUTO_LAND: Mode.LAND,
            }
            mode = table.get(sub)
            return None if mode is None else (mode, px4_custom_mode(main, sub))
        if main == PX4_OFFBOARD:
            return Mode.OFFBOARD, px4_custom_mode(PX4_OFFBOARD)
        if main in (PX4_POSCTL, PX4_ALTCTL):
            # Without sticks these hold position (altitude) like Hold.
            return Mode.HOLD, px4_custom_mode(main)
        return None  # MANUAL / ACRO / STABILIZED need RC; MISSION needs a mission

    TEXTS = {
        "ready": ((M.MAV_SEVERITY_INFO, "[commander] Ready for takeoff!"),),
        "takeoff_detected": ((M.MAV_SEVERITY_INFO, "Takeoff detected"),),
        "landed": ((M.MAV_SEVERITY_INFO, "Landing detected"),),
        "offboard_lost": (
            (M.MAV_SEVERITY_CRITICAL, "Failsafe activated: entering Hold for {hold_s} seconds"),
        ),
        "failsafe_action": ((M.MAV_SEVERITY_CRITICAL, "Failsafe activated: No offboard signal"),),
        "armed": ((M.MAV_SEVERITY_INFO, "Armed by external command"),),
        "disarmed": ((M.MAV_SEVERITY_INFO, "Disarmed by external command"),),
        "fence_breach": ((M.MAV_SEVERITY_CRITICAL, "Geofence violated: {fence}"),),
    }

    def streams_origin(self) -> bool:
        # PX4 sends GPS_GLOBAL_ORIGIN only on REQUEST_MESSAGE or when it changes; an interval
        # for it is ACCEPTED and sends nothing.
        return False

    def takeoff_height_m(self, v: Vehicle, param7: float, home_alt_m: float) -> float:
        # PX4: param7 is an AMSL altitude; NaN means MIS_TAKEOFF_ALT above home, and an altitude
        # below home + MIS_TAKEOFF_ALT is raised to it ("Using minimum takeoff altitude").
        minimum = v.params["MIS_TAKEOFF_ALT"]
        if math.isfinite(param7):
            return max(param7 - home_alt_m, minimum)
        return minimum


class ArduCopter(Personality):
    name = "ardupilot"
    flavour = Flavour.ARDUCOPTER
    autopilot = M.MAV_AUTOPILOT_ARDUPILOTMEGA
    params = ARDUCOPTER_PARAMS
    encoding = Encoding.CAST
    default_rates_hz = tm.ARDU_DEFAULT_RATES_HZ
    flight_sw_version = (4 << 24) | (5 << 16) | (7 << 8) | 0xFF  # 4.5.7 official
    capabilities = (
        Personality.capabilities
        | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
        | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    )

    _DECODE = {
        AC_STABILIZE: Mode.MANUAL,
        AC_ACRO: Mode.MANUAL,
        AC_ALT_HOLD: Mode.MANUAL,
        AC_GUIDED: Mode.GUIDED,
        AC_LOITER: Mode.HOLD,
        AC_POSHOLD: Mode.HOLD,
        AC_BRAKE: Mode.HOLD,
        AC_RTL: Mode.RTL,
        AC_SMART_RTL: Mode.RTL,
        AC_LAND: Mode.LAND,
    }
    _REPORT = {
        Mode.MANUAL: AC_STABILIZE,
        Mode.GUIDED: AC_GUIDED,
        Mode.HOLD: AC_LOITER,
        Mode.RTL: AC_RTL,
        Mode.LAND: AC_LAND,
        Mode.TAKEOFF: AC_GUIDED,
        Mode.OFFBOARD: AC_GUIDED,
    }

    def mode_report(self, v: Vehicle) -> tuple[int, int]:
        custom = v.mode_variant if v.mode_variant is not None else self._REPORT[v.mode]
        base = (
            M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            | M.MAV_MODE_FLAG_STABILIZE_ENABLED
            | M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        )
        if v.mode in (Mode.GUIDED, Mode.RTL, Mode.LAND, Mode.HOLD):
            base |= M.MAV_MODE_FLAG_GUIDED_ENABLED
        return base, custom

    def decode_mode(self, custom_mode: int) -> tuple[Mode, int] | None:
        mode = self._DECODE.get(custom_mode)
        return None if mode is None else (mode, custom_mode)

    def takeoff_height_m(self, v: Vehicle, param7: float, home_alt_m: float) -> float:
        return param7  # ArduCopter: metres above home

    def follows_throttle(self, custom_mode: int) -> bool:
        return custom_mode in (AC_ALT_HOLD, AC_LOITER, AC_POSHOLD)

    TEXTS = {
        "boot": (
            (M.MAV_SEVERITY_INFO, "ArduCopter V4.7.0-dev (90700977)"),
            (M.MAV_SEVERITY_INFO, "Frame: QUAD/PLUS"),
        ),
        "origin_set": (
            (M.MAV_SEVERITY_INFO, "EKF3 IMU0 origin set"),
            (M.MAV_SEVERITY_INFO, "EKF3 IMU0 is using GPS"),
        ),
        "prearm_wait": ((M.MAV_SEVERITY_CRITICAL, "PreArm: EKF3 still initialising"),),
        "armed": ((M.MAV_SEVERITY_INFO, "Arming motors"),),
        "disarmed": ((M.MAV_SEVERITY_INFO, "Disarming motors"),),
        "takeoff_detected": (
            (M.MAV_SEVERITY_INFO, "EKF3 IMU0 MAG0 in-flight yaw alignment complete"),
        ),
        "fence_breach": ((M.MAV_SEVERITY_CRITICAL, "Fence Breached: {fence}"),),
        "fence_clear": ((M.MAV_SEVERITY_INFO, "Fence breach cleared"),),
    }

    def result(self, r: Result) -> int:
        if r in (Result.DENIED, Result.TEMPORARILY_REJECTED):
            return int(M.MAV_RESULT_FAILED)
        return int(_RESULT[r])


#: events whose STATUSTEXT both fidelities send
ALWAYS_TEXTS = frozenset({"fence_breach", "fence_clear"})

PERSONALITIES: dict[str, type[Personality]] = {"px4": Px4, "ardupilot": ArduCopter}


@dataclass
class Counters:
    """What one vehicle received and did not act on (and why)."""

    rx: int = 0
    bad_data: int = 0
    other_system: int = 0
    other_component: int = 0
    ignored: int = 0
    unsupported_commands: int = 0
    setpoints: int = 0
    setpoints_rejected: int = 0
    unknown_params: int = 0
    signature_rejected: int = 0  # MAVLink 2 signing set up: unsigned / wrong key / replayed
    signed: int = 0  # frames taken with a valid signature
    unsigned_accepted: int = 0  # signing set up, taken unsigned all the same (RADIO_STATUS...)
    by_type: dict[str, int] = field(default_factory=dict)

    def summary(self) -> str:
        return (
            f"rx={self.rx} bad={self.bad_data} other_sysid={self.other_system} "
            f"other_compid={self.other_component} ignored={self.ignored} "
            f"unsupported_cmds={self.unsupported_commands} setpoints={self.setpoints} "
            f"setpoints_rejected={self.setpoints_rejected} unknown_params={self.unknown_params} "
            f"signature_rejected={self.signature_rejected} signed={self.signed} "
            f"unsigned_accepted={self.unsigned_accepted}"
        )


SnapshotFn = Callable[[], Snapshot]


class VehicleLink:
    """One vehicle as seen on the wire: its personality, identity, streams and counters."""

    def __init__(
        self,
        index: int,
        personality: Personality,
        vehicle: Vehicle,
        layout: Layout,
        schedule: Schedule,
        faults: Faults,
        *,
        firmware: bool = False,
        clock_offset_s: float = 0.0,
    ) -> None:
        self.index = index
        self.sysid = index + 1
        self.compid = M.MAV_COMP_ID_AUTOPILOT1
        self.personality = personality
        self.vehicle = vehicle
        self.layout = layout
        self.schedule = schedule
        self.faults = faults
        self.counters = Counters()
        #: ``firmware`` fidelity: STATUSTEXT, boot sequence and stream quirks of the real stack
        self.firmware = firmware
        #: added to SYSTEM_TIME.time_unix_usec (per-vehicle GPS clock offset) [s]
        self.clock_offset_s = clock_offset_s
        self.uid = 0x5B1D0000 + self.sysid
        self.geoid_sep_m = 47.0
        self._home_geo: tuple[float, float, float] | None = None
        self._home_at: F64 | None = None
        self.fence = FenceItems(index, self._north_east)

    # ------------------------------------------------------------ geometry
    def home_geodetic(self) -> tuple[float, float, float]:
        h = self.vehicle.home_ned
        if self._home_at is None or not np.array_equal(self._home_at, h):
            from .geo import ned_to_geodetic

            one = Layout(
                self.layout.origin_lat_deg[self.index : self.index + 1],
                self.layout.origin_lon_deg[self.index : self.index + 1],
                self.layout.origin_alt_m[self.index : self.index + 1],
                self.layout.start_ned[self.index : self.index + 1],
            )
            lat, lon, alt = ned_to_geodetic(one, h[None, :])
            self._home_geo = (float(lat[0]), float(lon[0]), float(alt[0]))
            self._home_at = h.copy()
        assert self._home_geo is not None
        return self._home_geo

    def _north_east(self, lat: float, lon: float) -> tuple[float, float]:
        """A fence vertex in this vehicle's local frame (north, east) [m]."""
        ned = geodetic_to_ned(self.layout, self.index, lat, lon, self.home_alt_m())
        return float(ned[0]), float(ned[1])

    def home_alt_m(self) -> float:
        return self.home_geodetic()[2]

    def armed_time_s(self, now_s: float) -> float:
        return max(0.0, now_s - self.vehicle.armed_at_s) if self.vehicle.armed else 0.0

    def battery(self, now_s: float) -> tuple[float, int]:
        frac = max(0.05, 1.0 - self.armed_time_s(now_s) / tm.BATTERY_ENDURANCE_S)
        cell = tm.BATTERY_EMPTY_V_CELL + frac * (tm.BATTERY_FULL_V_CELL - tm.BATTERY_EMPTY_V_CELL)
        return cell * tm.BATTERY_CELLS, int(round(100.0 * frac))

    # ------------------------------------------------------------- dispatch
    def handle(self, msg: Msg, now_s: float, snap: SnapshotFn) -> list[Msg]:
        """Act on one received message; return the replies (in order)."""
        c = self.counters
        c.rx += 1
        kind = msg.get_type()
        if kind == "BAD_DATA" or kind.startswith("UNKNOWN"):
            c.bad_data += 1
            return []
        c.by_type[kind] = c.by_type.get(kind, 0) + 1
        handler = self._HANDLERS.get(kind)
        if handler is None:
            if c.by_type[kind] == 1:
                log.debug("vehicle %d: ignoring %s messages", self.index, kind)
            c.ignored += 1
            return []
        target = getattr(msg, "target_system", None)
        if target is not None and target not in (0, self.sysid):
            c.other_system += 1
            return []
        comp = getattr(msg, "target_component", None)
        if comp is not None and comp not in (0, self.compid) and kind != "REQUEST_DATA_STREAM":
            c.other_component += 1
            return []
        return handler(self, msg, now_s, snap)

    # ------------------------------------------------------------- commands
    def _ack(self, msg: Msg, command: int, result: int) -> Msg:
        return mav.MAVLink_command_ack_message(
            command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )

    def _on_command_long(self, msg: Any, now_s: float, snap: SnapshotFn) -> list[Msg]:
        params = (
            msg.param1,
            msg.param2,
            msg.param3,
            msg.param4,
            msg.param5,
            msg.param6,
            msg.param7,
        )
        return self._command(msg, int(msg.command), params, None, now_s, snap)

    def _on_command_int(self, msg: Any, now_s: float, snap: SnapshotFn) -> list[Msg]:
        x = msg.x / 1e7 if msg.x != 0 or msg.y != 0 else math.nan
        y = msg.y / 1e7 if msg.x != 0 or msg.y != 0 else math.nan
        if msg.frame in (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_OFFSET_NED):
            x, y = float(msg.x), float(msg.y)
        params = (msg.param1, msg.param2, msg.param3, msg.param4, x, y, msg.z)
        return self._command(msg, int(msg.command), params, int(msg.frame), now_s, snap)

    def _command(
        self,
        msg: Msg,
        cmd: int,
        p: tuple[float, ...],
        frame: int | None,
        now_s: float,
        snap: SnapshotFn,
    ) -> list[Msg]:
        v, pers = self.vehicle, self.personality
        extra: list[Msg] = []
        r: Result
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            force = any(abs(p[1] - k) < 0.5 for k in FORCE_ARM_MAGIC)
            r = v.arm(now_s, force=force) if p[0] >= 0.5 else v.disarm(now_s, force=force)
        elif cmd == M.MAV_CMD_NAV_TAKEOFF:
            height = pers.takeoff_height_m(v, p[6], self.home_alt_m())
            r = v.takeoff(now_s, height)
        elif cmd == M.MAV_CMD_NAV_LAND:
            r = v.land(now_s)
        elif cmd == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            r = v.rtl(now_s)
        elif cmd == M.MAV_CMD_DO_SET_MODE:
            r = self._set_mode(int(p[0]) if math.isfinite(p[0]) else 0, p, now_s)
        elif cmd == M.MAV_CMD_NAV_LOITER_UNLIM and pers.flavour is Flavour.PX4:
            r = v.set_mode(now_s, Mode.HOLD) if not v.on_ground else Result.DENIED
        elif cmd == M.MAV_CMD_DO_REPOSITION:
            r = self._reposition(p, frame, now_s)
        elif cmd == M.MAV_CMD_DO_CHANGE_SPEED:
            r = v.set_speed(p[1]) if math.isfinite(p[1]) else Result.DENIED
        elif cmd == M.MAV_CMD_DO_SET_HOME:
            r = self._set_home(p, frame)
        elif cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            r = self._set_interval(p[0], p[1], now_s)
        elif cmd == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            r, extra = self._get_interval(p[0])
        elif cmd == M.MAV_CMD_REQUEST_MESSAGE:
            r, extra = self._request_message(p[0], now_s, snap)
        elif cmd == M.MAV_CMD_GET_HOME_POSITION:  # deprecated, still answered by both stacks
            r, extra = self._request_message(float(M.MAVLINK_MSG_ID_HOME_POSITION), now_s, snap)
        elif cmd == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            r = Result.ACCEPTED
            extra = [tm.build_autopilot_version(self, snap())]
        else:
            self.counters.unsupported_commands += 1
            r = Result.UNSUPPORTED
        code = pers.result(r)
        log.debug(
            "vehicle %d: command %d (%g) from %d/%d -> %s",
            self.index,
            cmd,
            p[0],
            msg.get_srcSystem(),
            msg.get_srcComponent(),
            r.name,
        )
        return [self._ack(msg, cmd, code), *extra]

    def _set_mode(self, base: int, p: tuple[float, ...], now_s: float) -> Result:
        if not base & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return Result.UNSUPPORTED if self.personality.flavour is Flavour.PX4 else Result.FAILED
        if self.personality.flavour is Flavour.PX4:
            main = int(p[1]) if math.isfinite(p[1]) else 0
            sub = int(p[2]) if math.isfinite(p[2]) else 0
            custom = px4_custom_mode(main, sub)
        else:
            custom = int(p[1]) if math.isfinite(p[1]) else -1
        return self._set_custom_mode(custom, now_s)

    def _set_custom_mode(self, custom: int, now_s: float) -> Result:
        decoded = self.personality.decode_mode(custom)
        if decoded is None:
            return Result.DENIED
        mode, variant = decoded
        r = self.vehicle.set_mode(now_s, mode, variant)
        if r is Result.ACCEPTED and self.firmware:
            self.vehicle.follows_throttle = self.personality.follows_throttle(variant)
        return r

    def _reposition(self, p: tuple[float, ...], frame: int | None, now_s: float) -> Result:
        v = self.vehicle
        lat, lon, alt = p[4], p[5], p[6]
        here = v.pos.copy()
        cur_lat, cur_lon, cur_alt = self._geodetic_of(here)
        lat = lat if math.isfinite(lat) else cur_lat
        lon = lon if math.isfinite(lon) else cur_lon
        if not math.isfinite(alt):
            alt = cur_alt
        elif frame in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            alt = alt + self.home_alt_m()
        if not _plausible(lat, lon, alt):
            return Result.DENIED
        target = geodetic_to_ned(self.layout, self.index, lat, lon, alt)
        speed = p[0] if math.isfinite(p[0]) and p[0] > 0 else math.nan
        return v.goto(now_s, target, speed)

    def _geodetic_of(self, ned: F64) -> tuple[float, float, float]:
        import pymap3d

        i, lay = self.index, self.layout
        lat, lon, alt = pymap3d.ned2geodetic(
            ned[0],
            ned[1],
            ned[2],
            lay.origin_lat_deg[i],
            lay.origin_lon_deg[i],
            lay.origin_alt_m[i],
        )
        return float(lat), float(lon), float(alt)

    def _set_home(self, p: tuple[float, ...], frame: int | None) -> Result:
        v = self.vehicle
        if p[0] >= 0.5:
            v.home_ned = v.pos.copy()
            return Result.ACCEPTED
        if not _plausible(p[4], p[5], p[6]):
            return Result.DENIED
        v.home_ned = geodetic_to_ned(self.layout, self.index, p[4], p[5], p[6])
        return Result.ACCEPTED

    def _set_interval(self, msg_id_f: float, interval_us: float, now_s: float) -> Result:
        if not math.isfinite(msg_id_f) or int(msg_id_f) not in tm.STREAM_COLUMN:
            return Result.UNSUPPORTED
        msg_id = int(msg_id_f)
        if (
            self.firmware
            and msg_id == M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN
            and not self.personality.streams_origin()
        ):
            return Result.ACCEPTED  # and nothing is sent (PX4)
        if not math.isfinite(interval_us) or interval_us == 0:
            hz = self.schedule.default_hz(msg_id)
        elif interval_us < 0:
            hz = 0.0
        else:
            hz = min(1e6 / interval_us, 250.0)
        self.schedule.set_rate(self.index, msg_id, hz, now_s)
        return Result.ACCEPTED

    def _get_interval(self, msg_id_f: float) -> tuple[Result, list[Msg]]:
        if not math.isfinite(msg_id_f):
            return Result.DENIED, []
        msg_id = int(msg_id_f)
        if msg_id not in tm.STREAM_COLUMN:
            return Result.ACCEPTED, [mav.MAVLink_message_interval_message(msg_id, 0)]
        hz = self.schedule.rate_hz(self.index, msg_id)
        us = int(round(1e6 / hz)) if hz > 0 else -1
        return Result.ACCEPTED, [mav.MAVLink_message_interval_message(msg_id, us)]

    def _request_message(
        self, msg_id_f: float, now_s: float, snap: SnapshotFn
    ) -> tuple[Result, list[Msg]]:
        builder = tm.BUILDERS.get(int(msg_id_f)) if math.isfinite(msg_id_f) else None
        if builder is None:
            self.counters.unsupported_commands += 1
            return Result.UNSUPPORTED, []
        out = builder(self, snap())
        if out is None:
            return Result.TEMPORARILY_REJECTED, []
        return Result.ACCEPTED, [out]

    def event_messages(self, events: list[str], snap: SnapshotFn) -> list[Msg]:
        """STATUSTEXT (and one-shot messages) for the vehicle's events (``firmware`` only)."""
        out: list[Msg] = []
        if not self.firmware:  # the safety messages only (a GCS must hear of a fence breach)
            events = [ev for ev in events if ev in ALWAYS_TEXTS]
        hold_s = self.vehicle.params.values.get("COM_FAIL_ACT_T", 0.0)
        fence = self.vehicle.fence_breach
        for ev in events:
            for severity, text in self.personality.TEXTS.get(ev, ()):
                out.append(statustext(severity, text.format(hold_s=int(hold_s), fence=fence)))
            if ev == "origin_set" and not self.personality.streams_origin():
                origin = tm.build_gps_global_origin(self, snap())
                if origin is not None:
                    out.append(origin)  # PX4: sent once when it changes
        return out

    # ------------------------------------------------------- other messages
    def _on_rc_channels_override(self, msg: Any, now_s: float, snap: SnapshotFn) -> list[Msg]:
        if self.personality.flavour is Flavour.ARDUCOPTER and self.firmware:
            self.vehicle.throttle(now_s, float(msg.chan3_raw))
        else:
            self.counters.ignored += 1
        return []

    def _on_set_mode(self, msg: Any, now_s: float, snap: SnapshotFn) -> list[Msg]:
        if not msg.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            r = Result.UNSUPPORTED
        else:
            r = self._set_custom_mode(int(msg.custom_mode), now_s)
        # PX4 turns SET_MODE into DO_SET_MODE and acks that; ArduPilot acks the message id.
        cmd = M.MAV_CMD_DO_SET_MODE if self.personality.flavour is Flavour.PX4 else 11
        return [self._ack(msg, cmd, self.personality.result(r))]

    def _on_request_data_stream(self, msg: Any, now_s: float, snap: SnapshotFn) -> list[Msg]:
        if self.personality.flavour is not Flavour.ARDUCOPTER:
            self.counters.ignored += 1
            return []
        groups = (
            list(tm.ARDU_STREAM_GROUPS)
            if msg.req_stream_id == M.MAV_DATA_STREAM_ALL
            else [msg.req_stream_id]
        )
        hz = min(float(msg.req_message_rate), 250.0) if msg.start_stop else 0.0
        for g in groups:
            for msg_id in tm.ARDU_STREAM_GROUPS.get(g, ()):
                self.schedule.set_rate(self.index, msg_id, hz, now_s)
        return []

    def _on_position_target_local(self, msg: Any, now_s: float, snap: SnapshotFn) -> list[Msg]:
        self._take_setpoint(self._local_setpoint(msg), now_s)
        return []

    def _on_position_target_global(self, msg: Any, now_s: float, snap: SnapshotFn) -> list[Msg]:
        self._take_setpoint(self._global_setpoint(msg), now_s)
        return []

    def _take_setpoint(self, sp: Setpoint | None, now_s: float) -> None:
        """Count a decoded setpoint (None: unusable) and hand it to the autopilot."""
        c = self.counters
        c.setpoints += 1
        if sp is None or not self.vehicle.external_setpoint(now_s, sp):
            c.setpoints_rejected += 1

    def _masks(self, type_mask: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        bits = np.array([(type_mask >> b) & 1 == 0 for b in range(9)])
        use_pos, use_vel, use_acc = bits[0:3], bits[3:6], bits[6:9]
        if type_mask & TM_FORCE and use_acc.any():
            return None  # force setpoints are not supported (neither autopilot flies them)
        if self.personality.flavour is Flavour.ARDUCOPTER:
            # ArduPilot: a group is used unless all of its bits are set; then all its axes.
            use_pos = np.full(3, bool(use_pos.any()))
            use_vel = np.full(3, bool(use_vel.any()))
            use_acc = np.full(3, bool(use_acc.any()))
        if not (use_pos.any() or use_vel.any() or use_acc.any()):
            return None
        return use_pos, use_vel, use_acc

    def _local_setpoint(self, msg: Any) -> Setpoint | None:
        masks = self._masks(int(msg.type_mask))
        if masks is None:
            return None
        use_pos, use_vel, use_acc = masks
        frame = int(msg.coordinate_frame)
        pos = _finite_or_nan([msg.x, msg.y, msg.z])
        vel = _finite_or_nan([msg.vx, msg.vy, msg.vz])
        acc = _finite_or_nan([msg.afx, msg.afy, msg.afz])
        here = self.vehicle.pos
        yaw = float(self.vehicle.phys.yaw[self.index])
        body = frame in (M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_OFFSET_NED, M.MAV_FRAME_BODY_FRD)
        if frame == M.MAV_FRAME_LOCAL_NED or frame == M.MAV_FRAME_BODY_NED:
            pass
        elif frame == M.MAV_FRAME_LOCAL_OFFSET_NED:
            pos = here + pos
        elif frame in (M.MAV_FRAME_BODY_OFFSET_NED, M.MAV_FRAME_BODY_FRD):
            pos = here + _rot_yaw(pos, yaw)
        else:
            return None
        if body:
            vel, acc = _rot_yaw(vel, yaw), _rot_yaw(acc, yaw)
        return self._make_setpoint(pos, vel, acc, use_pos, use_vel, use_acc, msg)

    def _global_setpoint(self, msg: Any) -> Setpoint | None:
        masks = self._masks(int(msg.type_mask))
        if masks is None:
            return None
        use_pos, use_vel, use_acc = masks
        frame = int(msg.coordinate_frame)
        alt = float(msg.alt)
        if frame in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            alt += self.home_alt_m()
        elif frame not in (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT):
            return None
        if use_pos.any():
            lat, lon = msg.lat_int / 1e7, msg.lon_int / 1e7
            if not _plausible(lat, lon, alt):
                return None
            pos = geodetic_to_ned(self.layout, self.index, lat, lon, alt)
        else:
            pos = np.full(3, np.nan)
        vel = _finite_or_nan([msg.vx, msg.vy, msg.vz])
        acc = _finite_or_nan([msg.afx, msg.afy, msg.afz])
        return self._make_setpoint(pos, vel, acc, use_pos, use_vel, use_acc, msg)

    @staticmethod
    def _make_setpoint(
        pos: F64,
        vel: F64,
        acc: F64,
        use_pos: np.ndarray,
        use_vel: np.ndarray,
        use_acc: np.ndarray,
        msg: Any,
    ) -> Setpoint:
        tmask = int(msg.type_mask)
        yaw = float(msg.yaw) if not tmask & TM_YAW else math.nan
        yaw_rate = float(msg.yaw_rate) if not tmask & TM_YAW_RATE else math.nan
        # Non-finite values count as "not given" (the autopilots check PX4_ISFINITE / isfinite).
        return Setpoint(
            np.where(use_pos & np.isfinite(pos), pos, np.nan),
            np.where(use_vel & np.isfinite(vel), vel, np.nan),
            np.where(use_acc & np.isfinite(acc), acc, 0.0),
            yaw if math.isfinite(yaw) else math.nan,
            yaw_rate if math.isfinite(yaw_rate) else math.nan,
        )

    # ----------------------------------------------------------- parameters
    def _param_value(self, name: str) -> Msg:
        store = self.vehicle.params
        idx = store.index_of(name)
        assert idx is not None
        spec = store.specs[idx]
        raw = encode_value(store[name], spec.mav_type, store.encoding)
        return mav.MAVLink_param_value_message(
            name.encode("ascii"), raw, spec.mav_type, len(store), idx
        )

    def _on_param_request_list(self, msg: Any, now_s: float, snap: SnapshotFn) -> list[Msg]:
        return [self._param_value(s.name) for s in self.vehicle.params.specs]

    def _on_param_request_read(self, msg: Any, now_s: float, snap: SnapshotFn) -> list[Msg]:
        store = self.vehicle.params
        if msg.param_index >= 0:
            if msg.param_index >= len(store):
                self.counters.unknown_params += 1
                return []
            return [self._param_value(store.specs[msg.param_index].name)]
        name = _param_name(msg.param_id)
        if store.index_of(name) is None:
            self.counters.unknown_params += 1
            log.debug("vehicle %d: no parameter %r (no reply, as the autopilot)", self.index, name)
            return []
        return [self._param_value(name)]

    def _on_param_set(self, msg: Any, now_s: float, snap: SnapshotFn) -> list[Msg]:
        store = self.vehicle.params
        name = _param_name(msg.param_id)
        idx = store.index_of(name)
        if idx is None:
            self.counters.unknown_params += 1
            log.debug("vehicle %d: PARAM_SET of unknown %r (no reply)", self.index, name)
            return []
        if name not in ("MAV_SYS_ID", "SYSID_THISMAV"):  # would need a reboot: unchanged
            value = decode_value(float(msg.param_value), int(msg.param_type), store.encoding)
            store.set(name, value)
        return [self._param_value(name)]

    # ---------------------------------------------------------------- misc
    def _on_timesync(self, msg: Any, now_s: float, snap: SnapshotFn) -> list[Msg]:
        if msg.tc1 != 0:
            return []
        return [mav.MAVLink_timesync_message(int(now_s * 1e9), msg.ts1)]

    def _on_ping(self, msg: Any, now_s: float, snap: SnapshotFn) -> list[Msg]:
        if msg.target_system != 0:
            return []  # a reply to somebody's ping
        return [
            mav.MAVLink_ping_message(
                msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()
            )
        ]

    # mission protocol: fence items (sim_bridge.fence_items); mission and rally items have
    # none here: an empty list, an upload refused, a clear acknowledged
    def _on_mission_request_list(self, msg: Any, now_s: float, snap: SnapshotFn) -> list[Msg]:
        if msg.mission_type == FENCE:
            return self.fence.on_request_list(msg)
        return [
            mav.MAVLink_mission_count_message(
                msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type
            )
        ]

    def _on_mission_count(self, msg: Any, now_s: float, snap: SnapshotFn) -> list[Msg]:
        if msg.mission_type == FENCE:
            return self._fenced(self.fence.on_count(msg))
        return [
            mav.MAVLink_mission_ack_message(
                msg.get_srcSystem(),
                msg.get_srcComponent(),
                M.MAV_MISSION_UNSUPPORTED,
                msg.mission_type,
            )
        ]

    def _on_mission_item_int(self, msg: Any, now_s: float, snap: SnapshotFn) -> list[Msg]:
        if msg.mission_type != FENCE:
            self.counters.ignored += 1
            return []
        return self._fenced(self.fence.on_item(msg))

    def _on_mission_request_int(self, msg: Any, now_s: float, snap: SnapshotFn) -> list[Msg]:
        if msg.mission_type != FENCE:
            self.counters.ignored += 1
            return []
        return self.fence.on_request(msg, legacy=False)

    def _on_mission_request(self, msg: Any, now_s: float, snap: SnapshotFn) -> list[Msg]:
        if msg.mission_type != FENCE:
            self.counters.ignored += 1
            return []
        return self.fence.on_request(msg, legacy=True)

    def _on_mission_clear_all(self, msg: Any, now_s: float, snap: SnapshotFn) -> list[Msg]:
        if msg.mission_type in (FENCE, M.MAV_MISSION_TYPE_ALL):
            self._fenced(self.fence.on_clear(msg))
        return [
            mav.MAVLink_mission_ack_message(
                msg.get_srcSystem(),
                msg.get_srcComponent(),
                M.MAV_MISSION_ACCEPTED,
                msg.mission_type,
            )
        ]

    def _fenced(self, replies: list[Msg]) -> list[Msg]:
        """The vehicle enforces the fence items' polygon as they now are."""
        self.vehicle.fence_polygon = self.fence.polygon_ne
        return replies

    def _on_ignored(self, msg: Any, now_s: float, snap: SnapshotFn) -> list[Msg]:
        self.counters.ignored += 1
        return []

    _HANDLERS: dict[str, Callable[[VehicleLink, Any, float, SnapshotFn], list[Msg]]] = {
        "COMMAND_LONG": _on_command_long,
        "COMMAND_INT": _on_command_int,
        "SET_MODE": _on_set_mode,
        "REQUEST_DATA_STREAM": _on_request_data_stream,
        "SET_POSITION_TARGET_LOCAL_NED": _on_position_target_local,
        "SET_POSITION_TARGET_GLOBAL_INT": _on_position_target_global,
        "RC_CHANNELS_OVERRIDE": _on_rc_channels_override,
        "PARAM_REQUEST_LIST": _on_param_request_list,
        "PARAM_REQUEST_READ": _on_param_request_read,
        "PARAM_SET": _on_param_set,
        "TIMESYNC": _on_timesync,
        "PING": _on_ping,
        "MISSION_REQUEST_LIST": _on_mission_request_list,
        "MISSION_COUNT": _on_mission_count,
        "MISSION_CLEAR_ALL": _on_mission_clear_all,
        "MISSION_ITEM_INT": _on_mission_item_int,
        "MISSION_REQUEST_INT": _on_mission_request_int,
        "MISSION_REQUEST": _on_mission_request,
        "MISSION_ACK": _on_ignored,
    }


def statustext(severity: int, text: str) -> Msg:
    """One STATUSTEXT (text up to 50 characters, as both autopilots send it)."""
    return mav.MAVLink_statustext_message(severity, text.encode("ascii")[:50], 0, 0)


def _param_name(raw: str | bytes) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return raw.split("\x00", 1)[0]


def _plausible(lat: float, lon: float, alt: float) -> bool:
    """A geodetic point worth converting: on the globe, within 100 km of sea level."""
    return (
        math.isfinite(lat)
        and math.isfinite(lon)
        and math.isfinite(alt)
        and -90.0 <= lat <= 90.0
        and -180.0 <= lon <= 180.0
        and abs(alt) < 1e5
    )


def _finite_or_nan(values: list[float]) -> F64:
    a = np.array(values, dtype=np.float64)
    a[~np.isfinite(a)] = np.nan
    return a


def _rot_yaw(v: F64, yaw: float) -> F64:
    """Rotate a forward-right-down vector by ``yaw`` into north-east-down."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])
