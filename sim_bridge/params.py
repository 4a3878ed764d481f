"""Parameter tables of the two personalities, and the MAVLink float/int encodings (pure).

Only parameters the emulator honours are listed, with the autopilots' names, units and defaults.
PX4 sends INT32 parameters *bytewise* (the int's bytes in the float field), ArduPilot casts them.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import Enum

MAV_PARAM_TYPE_INT8 = 2
MAV_PARAM_TYPE_INT16 = 4
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9
_INT_TYPES = {1, 2, 3, 4, 5, 6}


class Encoding(Enum):
    BYTEWISE = "bytewise"
    CAST = "cast"


@dataclass(frozen=True, slots=True)
class ParamSpec:
    name: str
    mav_type: int
    default: float
    minimum: float
    maximum: float


def _f(name: str, default: float, lo: float, hi: float) -> ParamSpec:
    return ParamSpec(name, MAV_PARAM_TYPE_REAL32, default, lo, hi)


def _i(
    name: str, default: int, lo: int, hi: int, mav_type: int = MAV_PARAM_TYPE_INT32
) -> ParamSpec:
    return ParamSpec(name, mav_type, float(default), float(lo), float(hi))


PX4_PARAMS: tuple[ParamSpec, ...] = (
    _f("MIS_TAKEOFF_ALT", 2.5, 0.0, 80.0),  # takeoff altitude above home [m]
    _f("COM_OF_LOSS_T", 1.0, 0.0, 60.0),  # offboard loss timeout [s]
    _i("COM_OBL_RC_ACT", 0, -1, 7),  # offboard loss action (emulated: hold, or land if 4)
    _f("COM_DISARM_PRFLT", 10.0, -1.0, 20.0),  # auto-disarm armed on ground without takeoff [s]
    _f("COM_DISARM_LAND", 2.0, -1.0, 20.0),  # auto-disarm after landing [s]
    _f("MPC_XY_VEL_MAX", 12.0, 0.0, 20.0),  # horizontal speed limit [m/s]
    _f("MPC_XY_CRUISE", 5.0, 3.0, 20.0),  # auto-mode horizontal speed [m/s]
    _f("MPC_Z_VEL_MAX_UP", 3.0, 0.5, 8.0),  # climb speed limit [m/s]
    _f("MPC_Z_VEL_MAX_DN", 1.5, 0.5, 4.0),  # descent speed limit [m/s]
    _f("MPC_ACC_HOR", 3.0, 2.0, 15.0),  # horizontal acceleration limit [m/s^2]
    _f("MPC_ACC_UP_MAX", 4.0, 1.0, 15.0),
    _f("MPC_ACC_DOWN_MAX", 3.0, 1.0, 15.0),
    _f("MPC_TKO_SPEED", 1.5, 1.0, 5.0),  # takeoff climb speed [m/s]
    _f("MPC_LAND_SPEED", 0.7, 0.6, 2.0),  # final landing speed [m/s]
    _f("MPC_LAND_ALT1", 10.0, 0.0, 122.0),
    _f("MPC_LAND_ALT2", 5.0, 0.0, 122.0),
    _f("RTL_RETURN_ALT", 30.0, 0.0, 150.0),  # RTL altitude above home [m]
    _f("NAV_ACC_RAD", 2.0, 0.05, 200.0),
    _i("NAV_DLL_ACT", 0, 0, 6),
    _i("MAV_SYS_ID", 1, 1, 250),
    _i("COM_RC_IN_MODE", 4, 0, 4),
    # Position controller (mc_pos_control), used by the ``firmware`` fidelity.
    _f("MPC_XY_P", 0.95, 0.0, 2.0),  # horizontal position gain [1/s]
    _f("MPC_Z_P", 1.0, 0.1, 1.5),  # vertical position gain [1/s]
    _f("MPC_XY_VEL_P_ACC", 1.8, 1.2, 5.0),  # horizontal velocity P [1/s]
    _f("MPC_XY_VEL_I_ACC", 0.4, 0.0, 60.0),  # horizontal velocity I [1/s^2]
    _f("MPC_XY_VEL_D_ACC", 0.2, 0.1, 2.0),  # horizontal velocity D [-]
    _f("MPC_Z_VEL_P_ACC", 4.0, 2.0, 15.0),
    _f("MPC_Z_VEL_I_ACC", 2.0, 0.2, 3.0),
    _f("MPC_Z_VEL_D_ACC", 0.0, 0.0, 2.0),
    _f("MPC_TILTMAX_AIR", 45.0, 20.0, 89.0),  # maximum tilt in the air [deg]
    _f("MPC_JERK_AUTO", 4.0, 1.0, 80.0),  # auto-mode jerk limit [m/s^3]
    _f("MC_ROLL_P", 6.5, 0.0, 12.0),  # attitude P gain [1/s] (sets the attitude lag)
    _f("COM_FAIL_ACT_T", 5.0, 0.0, 25.0),  # hold this long before the failsafe action [s]
    # Geofence: a cylinder around home (0 = that limit off); the action on breach
    _i("GF_ACTION", 2, 0, 5),  # 0 none, 1 warning, 2 hold, 3 return, 4 terminate, 5 land
    _f("GF_MAX_HOR_DIST", 0.0, 0.0, 10000.0),  # from home [m]
    _f("GF_MAX_VER_DIST", 0.0, 0.0, 10000.0),  # above home [m]
)

#: ArduCopter 4.5 types: AP_Float -> REAL32, AP_Int8/16/32 -> INT8/16/32 (clients such as MAVSDK
#: ask for an integer parameter as an int and refuse a REAL32 answer).
ARDUCOPTER_PARAMS: tuple[ParamSpec, ...] = (
    _f("GUID_TIMEOUT", 3.0, 0.1, 5.0),  # velocity/accel target timeout [s]
    _f("WPNAV_SPEED", 1000.0, 20.0, 2000.0),  # horizontal speed [cm/s]
    _f("WPNAV_SPEED_UP", 250.0, 10.0, 1000.0),  # climb speed [cm/s]
    _f("WPNAV_SPEED_DN", 150.0, 10.0, 500.0),  # descent speed [cm/s]
    _f("WPNAV_ACCEL", 250.0, 50.0, 500.0),  # horizontal acceleration [cm/s^2]
    _i("PILOT_ACCEL_Z", 250, 50, 500, MAV_PARAM_TYPE_INT16),  # vertical acceleration [cm/s^2]
    _i("LAND_SPEED", 50, 30, 200, MAV_PARAM_TYPE_INT16),  # final landing speed [cm/s]
    _i("RTL_ALT", 1500, 200, 300000),  # RTL altitude [cm] (AP_Int32: MAVSDK reads it as int)
    _i("RTL_SPEED", 0, 0, 2000, MAV_PARAM_TYPE_INT16),  # 0 = WPNAV_SPEED [cm/s]
    _i("DISARM_DELAY", 10, 0, 127, MAV_PARAM_TYPE_INT8),  # auto-disarm [s]
    _i("SYSID_THISMAV", 1, 1, 255, MAV_PARAM_TYPE_INT16),
    _i("FS_GCS_ENABLE", 0, 0, 7, MAV_PARAM_TYPE_INT8),
    # Position controller (AC_PosControl, AC_WPNav, pilot), used by the ``firmware`` fidelity.
    _f("WPNAV_ACCEL_Z", 100.0, 50.0, 500.0),  # vertical acceleration [cm/s^2]
    _f("PSC_JERK_XY", 5.0, 1.0, 20.0),  # horizontal jerk limit [m/s^3]
    _f("PSC_JERK_Z", 5.0, 5.0, 50.0),  # vertical jerk limit [m/s^3]
    _f("PSC_POSXY_P", 1.0, 0.5, 2.0),  # horizontal position P [1/s]
    _f("PSC_VELXY_P", 2.0, 0.1, 6.0),  # horizontal velocity P [1/s]
    _f("PSC_VELXY_I", 1.0, 0.02, 1.0),  # horizontal velocity I [1/s^2]
    _f("PSC_VELXY_D", 0.25, 0.0, 1.0),  # horizontal velocity D [-] (4.7; 0.5 up to 4.4)
    _f("PSC_POSZ_P", 1.0, 1.0, 3.0),  # vertical position P [1/s]
    _f("PSC_VELZ_P", 5.0, 1.0, 8.0),  # vertical velocity P [1/s]
    _f("ATC_INPUT_TC", 0.15, 0.0, 1.0),  # attitude input time constant [s]
    _i("ANGLE_MAX", 3000, 1000, 8000, MAV_PARAM_TYPE_INT16),  # maximum lean angle [cdeg]
    _i("PILOT_SPEED_UP", 250, 50, 500, MAV_PARAM_TYPE_INT16),  # pilot climb rate [cm/s]
    _i("PILOT_SPEED_DN", 0, 0, 500, MAV_PARAM_TYPE_INT16),  # pilot descent, 0 = SPEED_UP [cm/s]
    _i("THR_DZ", 100, 0, 300, MAV_PARAM_TYPE_INT16),  # throttle dead zone around mid [PWM]
    # AC_Fence: circle around home and maximum altitude (polygons are not emulated)
    _i("FENCE_ENABLE", 0, 0, 1, MAV_PARAM_TYPE_INT8),
    _i("FENCE_TYPE", 7, 0, 15, MAV_PARAM_TYPE_INT8),  # 1 max alt, 2 circle, 4 polygon, 8 min alt
    _i("FENCE_ACTION", 1, 0, 7, MAV_PARAM_TYPE_INT8),  # 0 report, 1 RTL or land, 2 land, 4 brake
    _f("FENCE_ALT_MAX", 100.0, 10.0, 1000.0),  # above home [m]
    _f("FENCE_RADIUS", 300.0, 30.0, 10000.0),  # from home [m]
    _f("FENCE_MARGIN", 2.0, 1.0, 10.0),  # [m] (avoidance only; not emulated)
)


def encode_value(value: float, mav_type: int, encoding: Encoding) -> float:
    """The float that goes into PARAM_VALUE.param_value for ``value`` of ``mav_type``."""
    if mav_type not in _INT_TYPES:
        return float(value)
    if encoding is Encoding.CAST:
        return float(int(value))
    return float(struct.unpack("<f", struct.pack("<i", int(value)))[0])


def decode_value(raw: float, mav_type: int, encoding: Encoding) -> float:
    """The value a PARAM_SET.param_value of ``mav_type`` stands for."""
    if mav_type not in _INT_TYPES:
        return float(raw)
    if encoding is Encoding.CAST:
        return float(round(raw)) if math.isfinite(raw) else math.nan
    return float(struct.unpack("<i", struct.pack("<f", raw))[0])


class ParamStore:
    """Values of one vehicle's parameters, by name, in table order (for param_index)."""

    def __init__(self, specs: tuple[ParamSpec, ...], encoding: Encoding) -> None:
        self.specs = specs
        self.encoding = encoding
        self._index = {s.name: i for i, s in enumerate(specs)}
        self.values = {s.name: s.default for s in specs}
        #: incremented by every ``set``, so consumers can cache derived values
        self.version = 0

    def __getitem__(self, name: str) -> float:
        return self.values[name]

    def __len__(self) -> int:
        return len(self.specs)

    def index_of(self, name: str) -> int | None:
        return self._index.get(name)

    def set(self, name: str, value: float) -> bool:
        """Set ``name`` (clamped to its range); False if ``value`` is not a finite number."""
        spec = self.specs[self._index[name]]
        if not math.isfinite(value):
            return False
        if spec.mav_type in _INT_TYPES:
            value = float(round(value))
        self.values[name] = min(max(value, spec.minimum), spec.maximum)
        self.version += 1
        return True
