"""Telemetry: which messages each personality streams, at what rate, and how they are built (pure).

Builders read a ``Snapshot`` of the whole fleet (computed once per tick, vectorised) and return
pymavlink message objects; the server packs them with the vehicle's own MAVLink encoder.
Rates are in simulated time, so ``--speedup`` scales them with everything else.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav

from .physics import F64
from .vehicle import Flavour, LandedState

if TYPE_CHECKING:
    from .protocol import VehicleLink

M = mav  # short alias for constants

#: PX4 onboard-link defaults [Hz] (streamed without being asked).
PX4_DEFAULT_RATES_HZ: dict[int, float] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 30.0,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 10.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 20.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 2.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
    M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: 0.2,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: 2.0,
    M.MAVLINK_MSG_ID_VFR_HUD: 2.0,
    M.MAVLINK_MSG_ID_ALTITUDE: 10.0,
    # PX4 also streams ODOMETRY at 30 Hz here; it is off by default (big, and every client and the
    # companion would parse it): SET_MESSAGE_INTERVAL / MAVSDK set_rate_odometry() turn it on.
    M.MAVLINK_MSG_ID_ODOMETRY: 0.0,
}

#: ArduCopter streams only the heartbeat until asked (SET_MESSAGE_INTERVAL / REQUEST_DATA_STREAM).
ARDU_DEFAULT_RATES_HZ: dict[int, float] = {M.MAVLINK_MSG_ID_HEARTBEAT: 1.0}

#: ArduPilot REQUEST_DATA_STREAM groups -> the messages of each group that are emulated.
ARDU_STREAM_GROUPS: dict[int, tuple[int, ...]] = {
    M.MAV_DATA_STREAM_RAW_SENSORS: (),
    M.MAV_DATA_STREAM_EXTENDED_STATUS: (
        M.MAVLINK_MSG_ID_SYS_STATUS,
        M.MAVLINK_MSG_ID_GPS_RAW_INT,
        M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    ),
    M.MAV_DATA_STREAM_RC_CHANNELS: (),
    M.MAV_DATA_STREAM_RAW_CONTROLLER: (),
    M.MAV_DATA_STREAM_POSITION: (
        M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    ),
    M.MAV_DATA_STREAM_EXTRA1: (M.MAVLINK_MSG_ID_ATTITUDE,),
    M.MAV_DATA_STREAM_EXTRA2: (M.MAVLINK_MSG_ID_VFR_HUD,),
    M.MAV_DATA_STREAM_EXTRA3: (
        M.MAVLINK_MSG_ID_SYSTEM_TIME,
        M.MAVLINK_MSG_ID_BATTERY_STATUS,
        M.MAVLINK_MSG_ID_EKF_STATUS_REPORT,
    ),
}

SENSOR_GYRO = M.MAV_SYS_STATUS_SENSOR_3D_GYRO
SENSOR_ACCEL = M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
SENSOR_MAG = M.MAV_SYS_STATUS_SENSOR_3D_MAG
SENSOR_BARO = M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
SENSOR_GPS = M.MAV_SYS_STATUS_SENSOR_GPS
SENSOR_AHRS = M.MAV_SYS_STATUS_AHRS
SENSOR_BATTERY = M.MAV_SYS_STATUS_SENSOR_BATTERY
SENSOR_MOTORS = M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
SENSOR_PREARM = M.MAV_SYS_STATUS_PREARM_CHECK
SENSORS_ALWAYS = SENSOR_GYRO | SENSOR_ACCEL | SENSOR_MAG | SENSOR_BARO | SENSOR_BATTERY
SENSORS_PRESENT = SENSORS_ALWAYS | SENSOR_GPS | SENSOR_AHRS | SENSOR_MOTORS | SENSOR_PREARM

BATTERY_CELLS = 4
BATTERY_FULL_V_CELL = 4.15
BATTERY_EMPTY_V_CELL = 3.5
#: Minutes of armed time a full battery lasts (for a believable, slowly falling percentage).
BATTERY_ENDURANCE_S = 1500.0


@dataclass
class Snapshot:
    """Fleet state at ``t_s`` for building telemetry; geodetic arrays are filled lazily."""

    t_s: float
    unix_epoch_s: float
    pos: F64  # (N, 3) reported local NED [m] (true + estimator error)
    vel: F64  # (N, 3) [m/s]
    roll: F64
    pitch: F64
    yaw: F64
    yaw_rate: F64
    lat: F64 | None = None
    lon: F64 | None = None
    alt: F64 | None = None

    @property
    def time_boot_ms(self) -> int:
        return int(self.t_s * 1000.0) & 0xFFFFFFFF

    @property
    def time_usec(self) -> int:
        return int(self.t_s * 1e6)


Builder = Callable[["VehicleLink", Snapshot], mav.MAVLink_message | None]


def _deg7(x: float) -> int:
    return int(round(x * 1e7))


def build_heartbeat(v: VehicleLink, s: Snapshot) -> mav.MAVLink_message:
    base, custom = v.personality.mode_report(v.vehicle)
    if v.vehicle.armed:
        base |= M.MAV_MODE_FLAG_SAFETY_ARMED
    veh = v.vehicle
    if not veh.ready(s.t_s):
        status = M.MAV_STATE_BOOT
    elif veh.failsafe and veh.armed:
        status = M.MAV_STATE_CRITICAL
    elif veh.armed:
        status = M.MAV_STATE_ACTIVE
    else:
        status = M.MAV_STATE_STANDBY
    return mav.MAVLink_heartbeat_message(
        M.MAV_TYPE_QUADROTOR, v.personality.autopilot, base, custom, status, 3
    )


def build_local_position_ned(v: VehicleLink, s: Snapshot) -> mav.MAVLink_message | None:
    if not v.vehicle.origin_set(s.t_s):
        return None
    i = v.index
    p, q = s.pos[i], s.vel[i]
    return mav.MAVLink_local_position_ned_message(
        s.time_boot_ms, float(p[0]), float(p[1]), float(p[2]), float(q[0]), float(q[1]), float(q[2])
    )


def build_attitude(v: VehicleLink, s: Snapshot) -> mav.MAVLink_message:
    i = v.index
    return mav.MAVLink_attitude_message(
        s.time_boot_ms,
        float(s.roll[i]),
        float(s.pitch[i]),
        float(s.yaw[i]),
        0.0,
        0.0,
        float(s.yaw_rate[i]),
    )


def _quat(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def build_attitude_quaternion(v: VehicleLink, s: Snapshot) -> mav.MAVLink_message:
    i = v.index
    q = _quat(float(s.roll[i]), float(s.pitch[i]), float(s.yaw[i]))
    return mav.MAVLink_attitude_quaternion_message(
        s.time_boot_ms, *q, 0.0, 0.0, float(s.yaw_rate[i]), (0.0, 0.0, 0.0, 0.0)
    )


def build_odometry(v: VehicleLink, s: Snapshot) -> mav.MAVLink_message | None:
    """ODOMETRY as PX4 sends it: pose in the local NED frame, velocity in body FRD."""
    if not v.vehicle.origin_set(s.t_s):
        return None
    i = v.index
    roll, pitch, yaw = float(s.roll[i]), float(s.pitch[i]), float(s.yaw[i])
    p, vn = s.pos[i], s.vel[i]
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    # body = R^T ned, R = Rz(yaw) Ry(pitch) Rx(roll)
    n, e, d = float(vn[0]), float(vn[1]), float(vn[2])
    h1 = cy * n + sy * e  # after undoing yaw
    h2 = -sy * n + cy * e
    bx = cp * h1 - sp * d
    bz1 = sp * h1 + cp * d
    by = cr * h2 + sr * bz1
    bz = -sr * h2 + cr * bz1
    unknown = (math.nan,) + (0.0,) * 20  # covariance "unknown" (first element NaN)
    return mav.MAVLink_odometry_message(
        s.time_usec,
        M.MAV_FRAME_LOCAL_NED,
        M.MAV_FRAME_BODY_FRD,
        float(p[0]),
        float(p[1]),
        float(p[2]),
        _quat(roll, pitch, yaw),
        bx,
        by,
        bz,
        0.0,
        0.0,
        float(s.yaw_rate[i]),
        unknown,
        unknown,
        0,
        M.MAV_ESTIMATOR_TYPE_AUTOPILOT,
        100,
    )


def build_global_position_int(v: VehicleLink, s: Snapshot) -> mav.MAVLink_message | None:
    i = v.index
    q = s.vel[i]
    hdg = int(round(math.degrees(float(s.yaw[i])) % 360.0 * 100.0)) % 36000
    if not v.vehicle.origin_set(s.t_s):
        if not v.firmware or v.personality.flavour is not Flavour.ARDUCOPTER:
            return None
        # ArduCopter sends it anyway, with the stale (never set: zero) location.
        return mav.MAVLink_global_position_int_message(
            s.time_boot_ms, 0, 0, 0, 0, *(int(round(float(x) * 100.0)) for x in q), hdg
        )
    assert s.lat is not None and s.lon is not None and s.alt is not None
    home_alt = v.home_alt_m()
    return mav.MAVLink_global_position_int_message(
        s.time_boot_ms,
        _deg7(float(s.lat[i])),
        _deg7(float(s.lon[i])),
        int(round(float(s.alt[i]) * 1000.0)),
        int(round((float(s.alt[i]) - home_alt) * 1000.0)),
        int(round(float(q[0]) * 100.0)),
        int(round(float(q[1]) * 100.0)),
        int(round(float(q[2]) * 100.0)),
        hdg,
    )


def build_gps_raw_int(v: VehicleLink, s: Snapshot) -> mav.MAVLink_message:
    """GPS_RAW_INT; cog is always valid as both stacks send it (the heading when hovering)."""
    assert s.lat is not None and s.lon is not None and s.alt is not None
    i = v.index
    ready = v.vehicle.ready(s.t_s)
    lat, lon, alt = v.faults.gps_raw(i, float(s.lat[i]), float(s.lon[i]), float(s.alt[i]))
    q = s.vel[i]
    gs = math.hypot(float(q[0]), float(q[1]))
    cog = int(round(math.degrees(math.atan2(float(q[1]), float(q[0]))) % 360.0 * 100.0)) % 36000
    return mav.MAVLink_gps_raw_int_message(
        s.time_usec,
        M.GPS_FIX_TYPE_3D_FIX if ready else M.GPS_FIX_TYPE_NO_FIX,
        _deg7(lat) if ready else 0,
        _deg7(lon) if ready else 0,
        int(round(alt * 1000.0)) if ready else 0,
        90 if ready else 0xFFFF,
        130 if ready else 0xFFFF,
        int(round(gs * 100.0)),
        cog if gs > 0.2 else int(round(math.degrees(float(s.yaw[i])) % 360.0 * 100.0)) % 36000,
        12 if ready else 3,
        int(round((alt + v.geoid_sep_m) * 1000.0)) if ready else 0,
        int(round(v.faults.h_acc_m() * 1000.0)) if ready else 0,
        800 if ready else 0,
        200 if ready else 0,
        0,
        0,
    )


def build_sys_status(v: VehicleLink, s: Snapshot) -> mav.MAVLink_message:
    ready = v.vehicle.ready(s.t_s)
    enabled = SENSORS_PRESENT
    health = SENSORS_ALWAYS | SENSOR_MOTORS
    if ready:
        health |= SENSOR_GPS | SENSOR_AHRS
        if not v.vehicle.armed or v.vehicle.armed:
            health |= SENSOR_PREARM
    volts, remaining = v.battery(s.t_s)
    return mav.MAVLink_sys_status_message(
        SENSORS_PRESENT,
        enabled,
        health,
        250,
        int(volts * 1000.0),
        1500 if v.vehicle.armed else 50,
        remaining,
        int(v.faults.drop_rate_percent() * 100),
        0,
        0,
        0,
        0,
        0,
        0,
        0,
        0,
    )


def build_extended_sys_state(v: VehicleLink, s: Snapshot) -> mav.MAVLink_message:
    ls = v.vehicle.landed_state()
    return mav.MAVLink_extended_sys_state_message(M.MAV_VTOL_STATE_UNDEFINED, ls.value)


def build_home_position(v: VehicleLink, s: Snapshot) -> mav.MAVLink_message | None:
    if not v.vehicle.ready(s.t_s):
        return None
    h = v.vehicle.home_ned
    lat, lon, alt = v.home_geodetic()
    return mav.MAVLink_home_position_message(
        _deg7(lat),
        _deg7(lon),
        int(round(alt * 1000.0)),
        float(h[0]),
        float(h[1]),
        float(h[2]),
        (1.0, 0.0, 0.0, 0.0),
        0.0,
        0.0,
        0.0,
        s.time_usec,
    )


def build_gps_global_origin(v: VehicleLink, s: Snapshot) -> mav.MAVLink_message | None:
    if not v.vehicle.origin_set(s.t_s):
        return None
    lay, i = v.layout, v.index
    return mav.MAVLink_gps_global_origin_message(
        _deg7(float(lay.origin_lat_deg[i])),
        _deg7(float(lay.origin_lon_deg[i])),
        int(round(float(lay.origin_alt_m[i]) * 1000.0)),
        s.time_usec,
    )


def build_system_time(v: VehicleLink, s: Snapshot) -> mav.MAVLink_message:
    unix_s = s.unix_epoch_s + v.clock_offset_s + s.t_s
    return mav.MAVLink_system_time_message(int(unix_s * 1e6), s.time_boot_ms)


def build_battery_status(v: VehicleLink, s: Snapshot) -> mav.MAVLink_message:
    volts, remaining = v.battery(s.t_s)
    cell = int(volts / BATTERY_CELLS * 1000.0)
    cells = [cell] * BATTERY_CELLS + [0xFFFF] * (10 - BATTERY_CELLS)
    return mav.MAVLink_battery_status_message(
        0,
        M.MAV_BATTERY_FUNCTION_ALL,
        M.MAV_BATTERY_TYPE_LIPO,
        0x7FFF,
        cells,
        1500 if v.vehicle.armed else 50,
        int(v.armed_time_s(s.t_s) * 15.0 / 3.6),
        -1,
        remaining,
        0,
        M.MAV_BATTERY_CHARGE_STATE_OK,
        (0, 0, 0, 0),
        0,
        0,
    )


def build_vfr_hud(v: VehicleLink, s: Snapshot) -> mav.MAVLink_message | None:
    if s.alt is None:
        return None
    i = v.index
    q = s.vel[i]
    gs = math.hypot(float(q[0]), float(q[1]))
    hdg = int(round(math.degrees(float(s.yaw[i])) % 360.0)) % 360
    thr = 50 if v.vehicle.armed and not v.vehicle.on_ground else 0
    return mav.MAVLink_vfr_hud_message(gs, gs, hdg, thr, float(s.alt[i]), float(-q[2]))


def build_altitude(v: VehicleLink, s: Snapshot) -> mav.MAVLink_message | None:
    """ALTITUDE as PX4 fills it: AMSL, local (up), above home; no terrain or range sensor."""
    if s.alt is None or not v.vehicle.origin_set(s.t_s):
        return None
    i = v.index
    amsl = float(s.alt[i])
    return mav.MAVLink_altitude_message(
        s.time_usec,
        amsl,
        amsl,
        float(-s.pos[i, 2]),
        amsl - v.home_alt_m(),
        math.nan,
        math.nan,
    )


def build_ekf_status_report(v: VehicleLink, s: Snapshot) -> mav.MAVLink_message:
    """ArduPilot's EKF health: all estimates good once the origin is set, nothing before."""
    if not v.vehicle.origin_set(s.t_s):
        return mav.MAVLink_ekf_status_report_message(M.EKF_ATTITUDE, 1.0, 1.0, 1.0, 0.1, 0.0, 0.0)
    flags = (
        M.EKF_ATTITUDE
        | M.EKF_VELOCITY_HORIZ
        | M.EKF_VELOCITY_VERT
        | M.EKF_POS_HORIZ_REL
        | M.EKF_POS_HORIZ_ABS
        | M.EKF_POS_VERT_ABS
        | M.EKF_PRED_POS_HORIZ_REL
        | M.EKF_PRED_POS_HORIZ_ABS
    )
    return mav.MAVLink_ekf_status_report_message(flags, 0.02, 0.03, 0.02, 0.05, 0.0, 0.0)


def build_autopilot_version(v: VehicleLink, s: Snapshot) -> mav.MAVLink_message:
    p = v.personality
    return mav.MAVLink_autopilot_version_message(
        p.capabilities,
        p.flight_sw_version,
        0,
        0,
        0,
        (0,) * 8,
        (0,) * 8,
        (0,) * 8,
        0x26AC,
        0x0011,
        v.uid,
        (0,) * 18,
    )


BUILDERS: dict[int, Builder] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: build_heartbeat,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: build_local_position_ned,
    M.MAVLINK_MSG_ID_ATTITUDE: build_attitude,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: build_attitude_quaternion,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: build_global_position_int,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: build_gps_raw_int,
    M.MAVLINK_MSG_ID_SYS_STATUS: build_sys_status,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: build_extended_sys_state,
    M.MAVLINK_MSG_ID_HOME_POSITION: build_home_position,
    M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: build_gps_global_origin,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: build_system_time,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: build_battery_status,
    M.MAVLINK_MSG_ID_VFR_HUD: build_vfr_hud,
    M.MAVLINK_MSG_ID_EKF_STATUS_REPORT: build_ekf_status_report,
    M.MAVLINK_MSG_ID_ALTITUDE: build_altitude,
    M.MAVLINK_MSG_ID_ODOMETRY: build_odometry,
    M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: build_autopilot_version,
}

#: Messages whose builders need the geodetic arrays of the snapshot.
NEEDS_GEODETIC = frozenset(
    {
        M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        M.MAVLINK_MSG_ID_GPS_RAW_INT,
        M.MAVLINK_MSG_ID_VFR_HUD,
        M.MAVLINK_MSG_ID_ALTITUDE,
    }
)

#: Stream columns of the schedule table, in a fixed order.
STREAM_IDS: tuple[int, ...] = tuple(k for k in BUILDERS if k != M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
STREAM_COLUMN: dict[int, int] = {m: j for j, m in enumerate(STREAM_IDS)}
GEODETIC_COLUMNS = np.array([STREAM_COLUMN[m] for m in NEEDS_GEODETIC])
# the same as a mask over the stream columns: one lookup per emission, not a set test
_GEODETIC_MASK = np.zeros(max(STREAM_COLUMN.values()) + 1, dtype=bool)
_GEODETIC_MASK[GEODETIC_COLUMNS] = True


#: A deadline this close after a physics step counts as due at it [s] (rounding of the sums).
DUE_TOLERANCE_S = 1e-9


class Schedule:
    """Per-vehicle, per-message stream intervals and next deadlines, in simulated seconds.

    ``interval[i, j]`` is 0 when message ``STREAM_IDS[j]`` is off for vehicle ``i``.
    Deadlines advance by whole intervals (``next += period``), so rates do not drift. With
    ``aligned`` (lockstep) a stream starts on a whole multiple of its interval, so every vehicle
    asked for the same rate samples at the same simulated instants (one lockstep step for all).
    """

    def __init__(self, n: int, defaults_hz: dict[int, float], *, aligned: bool = False) -> None:
        self.n = n
        self.aligned = aligned
        self.defaults_hz = defaults_hz
        self._next: float | None = None
        self.interval = np.zeros((n, len(STREAM_IDS)))
        self.next_due = np.full((n, len(STREAM_IDS)), np.inf)
        for msg_id, hz in defaults_hz.items():
            for i in range(n):
                # Same phase for every vehicle: one wake-up and one snapshot serve them all.
                self.set_rate(i, msg_id, hz, now_s=0.0, phase=0.0)

    def set_rate(self, i: int, msg_id: int, hz: float, now_s: float, phase: float = 0.0) -> None:
        self._next = None
        j = STREAM_COLUMN[msg_id]
        if hz <= 0.0:
            self.interval[i, j] = 0.0
            self.next_due[i, j] = np.inf
            return
        period = 1.0 / hz
        self.interval[i, j] = period
        if self.aligned:
            self.next_due[i, j] = math.ceil(now_s / period - 1e-6) * period
        else:
            self.next_due[i, j] = now_s + period * phase

    def default_hz(self, msg_id: int) -> float:
        return self.defaults_hz.get(msg_id, 0.0)

    def rate_hz(self, i: int, msg_id: int) -> float:
        period = float(self.interval[i, STREAM_COLUMN[msg_id]])
        return 1.0 / period if period > 0.0 else 0.0

    def due(self, now_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(vehicle indices, columns) due at ``now_s``; their deadlines are advanced."""
        now_s += DUE_TOLERANCE_S  # deadlines are sums of intervals, steps multiples of dt
        if self.next_deadline() > now_s:
            return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
        self._next = None
        rows, cols = np.nonzero(self.next_due <= now_s)
        if rows.size:
            nxt = self.next_due[rows, cols] + self.interval[rows, cols]
            # Fell behind by more than a period (a stall): restart from now instead of bursting.
            late = nxt <= now_s
            nxt[late] = now_s + self.interval[rows[late], cols[late]]
            self.next_due[rows, cols] = nxt
        return rows, cols

    def needs_geodetic(self, cols: np.ndarray) -> bool:
        return bool(_GEODETIC_MASK[cols].any())

    def next_deadline(self) -> float:
        """Earliest deadline of any stream (cached until the table changes)."""
        if self._next is None:
            self._next = float(self.next_due.min()) if self.next_due.size else math.inf
        return self._next


__all__ = [
    "ARDU_DEFAULT_RATES_HZ",
    "ARDU_STREAM_GROUPS",
    "BUILDERS",
    "PX4_DEFAULT_RATES_HZ",
    "LandedState",
    "Schedule",
    "Snapshot",
]
