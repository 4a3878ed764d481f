"""What a vehicle link reports, in the vehicle's own frames (local NED at its EKF origin)."""

from __future__ import annotations

from dataclasses import dataclass

Vec3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class Kinematics:
    """One LOCAL_POSITION_NED sample.

    time_boot_s: vehicle clock [s]; pos_ned_m / vel_ned_m_s: local NED at the EKF origin;
    rx_perf_s: time.perf_counter() when the bytes arrived (latency measurement only).
    """

    time_boot_s: float
    pos_ned_m: Vec3
    vel_ned_m_s: Vec3
    rx_perf_s: float


@dataclass(frozen=True, slots=True)
class Attitude:
    """One ATTITUDE sample: vehicle clock [s] and roll, pitch, yaw [rad] (body FRD to NED)."""

    time_boot_s: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float


@dataclass(frozen=True, slots=True)
class GlobalFix:
    """One GLOBAL_POSITION_INT sample: WGS84 position, AMSL altitude, NED velocity."""

    time_boot_s: float
    lat_deg: float
    lon_deg: float
    alt_m: float
    relative_alt_m: float
    vel_ned_m_s: Vec3


@dataclass(frozen=True, slots=True)
class GeoPoint:
    """A geodetic point (the EKF origin or home): degrees and metres AMSL."""

    lat_deg: float
    lon_deg: float
    alt_m: float


@dataclass(frozen=True, slots=True)
class VehicleStatus:
    """The slow part of the vehicle state, from HEARTBEAT / SYS_STATUS / EXTENDED_SYS_STATE."""

    armed: bool
    mode: str
    landed_state: int  # MAV_LANDED_STATE_*: 1 on ground, 2 in air, 3 taking off, 4 landing
    gps_ok: bool
    prearm_ok: bool
    home_set: bool
    # the GPS's own horizontal accuracy estimate (GPS_RAW_INT h_acc) [m]; None when not reported
    h_acc_m: float | None = None
