"""Autopilot state machine of one vehicle: modes, arming, takeoff/land/RTL, setpoint watchdogs (pure).

A ``Vehicle`` owns row ``i`` of the shared ``Physics`` and writes that row's setpoints and limits.
It never reads a clock: every call takes ``now_s`` (simulated seconds). Mode numbers, message
fields and result codes belong to ``protocol``; here modes are the personality-neutral ``Mode``.
Results are ``Result`` values that the protocol turns into MAV_RESULT codes.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from enum import Enum, auto

import numpy as np

from .params import ParamStore
from .physics import F64, Physics

log = logging.getLogger(__name__)

#: A setpoint stream counts as alive while setpoints arrive at least this often [s] (> 2 Hz).
STREAM_GAP_S = 0.5
#: Takeoff / goto counts as reached within this distance [m].
REACHED_M = 0.15


class Flavour(Enum):
    PX4 = "px4"
    ARDUCOPTER = "ardupilot"


class Mode(Enum):
    HOLD = auto()  # PX4 AUTO.LOITER / POSCTL; ArduCopter LOITER, POSHOLD, BRAKE
    TAKEOFF = auto()  # PX4 AUTO.TAKEOFF
    LAND = auto()
    RTL = auto()
    OFFBOARD = auto()  # PX4 OFFBOARD
    GUIDED = auto()  # ArduCopter GUIDED
    MANUAL = auto()  # stick modes without sticks: no autonomous motion (hovers in place if flying)


class Result(Enum):
    ACCEPTED = auto()
    DENIED = auto()
    TEMPORARILY_REJECTED = auto()
    FAILED = auto()
    UNSUPPORTED = auto()


class LandedState(Enum):
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


@dataclass(slots=True)
class Setpoint:
    """One external setpoint in the vehicle's local NED frame; NaN = not given."""

    pos: F64
    vel: F64
    acc: F64
    yaw: float = math.nan
    yaw_rate: float = math.nan

    @property
    def uses_position(self) -> bool:
        return bool(np.any(~np.isnan(self.pos)))


@dataclass
class Timing:
    """Autopilot timings that are not parameters [s of simulated time]."""

    boot_s: float = 3.0  # until GPS fix, EKF origin and home: armable afterwards
    # Setpoint stream age needed before OFFBOARD is accepted. PX4's commander accepts as soon as
    # the last setpoint is recent (offboard_control_mode within its timeout), so 0 by default.
    offboard_warmup_s: float = 0.0
    ardu_land_disarm_s: float = 1.0  # ArduCopter disarms this long after touching down


@dataclass
class Vehicle:
    """The autopilot of vehicle ``i`` (row ``i`` of ``phys``)."""

    i: int
    flavour: Flavour
    params: ParamStore
    phys: Physics
    timing: Timing = field(default_factory=Timing)
    mode: Mode = Mode.HOLD
    #: the personality's exact mode number when the client chose it (e.g. BRAKE vs LOITER)
    mode_variant: int | None = None
    armed: bool = False
    armed_at_s: float = 0.0
    flown_since_arm: bool = False
    ground_since_s: float = 0.0
    home_ned: F64 = field(default_factory=lambda: np.zeros(3))
    setpoint: Setpoint | None = None
    setpoint_at_s: float = -math.inf
    stream_since_s: float = -math.inf
    guided_stopped: bool = False
    failsafe: str = ""
    _target: F64 = field(default_factory=lambda: np.zeros(3))
    _target_speed_m_s: float = math.nan
    _rtl_phase: int = 0
    _takeoff_active: bool = False
    _landing: bool = False

    def __post_init__(self) -> None:
        self.home_ned = self.phys.pos[self.i].copy()
        self._target = self.home_ned.copy()
        self.mode = Mode.HOLD if self.flavour is Flavour.PX4 else Mode.MANUAL

    # ----------------------------------------------------------------- state
    def ready(self, now_s: float) -> bool:
        """GPS fix, EKF origin and home are available (after the simulated boot)."""
        return now_s >= self.timing.boot_s

    @property
    def pos(self) -> F64:
        row: F64 = self.phys.pos[self.i]
        return row

    @property
    def on_ground(self) -> bool:
        return bool(self.phys.on_ground[self.i])

    def landed_state(self) -> LandedState:
        if self.on_ground and not (self._takeoff_active and self.armed):
            return LandedState.ON_GROUND
        if self._takeoff_active:
            return LandedState.TAKEOFF
        if self._landing:
            return LandedState.LANDING
        return LandedState.IN_AIR

    def height_m(self) -> float:
        """Height above the ground [m]."""
        return float(self.phys.ground_d[self.i] - self.pos[2])

    # -------------------------------------------------------------- commands
    def arm(self, now_s: float, force: bool = False) -> Result:
        if self.armed:
            return Result.ACCEPTED
        if not force:
            if not self.ready(now_s):
                return Result.TEMPORARILY_REJECTED
            if self.mode in (Mode.LAND, Mode.RTL):
                return Result.DENIED if self.flavour is Flavour.PX4 else Result.FAILED
            if self.mode is Mode.OFFBOARD and not self._stream_alive(now_s):
                return Result.DENIED
        self.armed = True
        self.armed_at_s = now_s
        self.ground_since_s = now_s
        self.flown_since_arm = False
        self.home_ned = self.pos.copy()
        if not self._takeoff_active:
            self._target = self.pos.copy()
        self.failsafe = ""
        log.info("vehicle %d: armed", self.i)
        return Result.ACCEPTED

    def disarm(self, now_s: float, force: bool = False, why: str = "command") -> Result:
        if not self.armed:
            return Result.ACCEPTED
        if not force and not self.on_ground:
            return Result.DENIED if self.flavour is Flavour.PX4 else Result.FAILED
        self.armed = False
        self._takeoff_active = False
        self._landing = False
        log.info("vehicle %d: disarmed (%s)", self.i, why)
        return Result.ACCEPTED

    def takeoff(self, now_s: float, height_m: float) -> Result:
        """Climb to ``height_m`` above home, then hold (PX4) / stay in GUIDED (ArduCopter)."""
        if not self.ready(now_s):
            return Result.TEMPORARILY_REJECTED
        if not math.isfinite(height_m) or height_m <= 0.0:
            return Result.DENIED
        if self.flavour is Flavour.ARDUCOPTER:
            if self.mode is not Mode.GUIDED or not self.armed:
                return Result.FAILED
            if not self.on_ground:
                return Result.FAILED  # ArduCopter: already flying
        elif not self.on_ground and not self._takeoff_active:
            # PX4 accepts a takeoff in the air as a climb/hold at the altitude.
            pass
        if self.flavour is Flavour.PX4:
            self._set_mode(Mode.TAKEOFF)
        else:
            self.guided_stopped = False
            self.setpoint = None
        xy = self.pos[:2].copy()
        self._target = np.array([xy[0], xy[1], self.home_ned[2] - height_m])
        self._takeoff_active = True
        self._landing = False
        return Result.ACCEPTED

    def land(self, now_s: float) -> Result:
        if not self.ready(now_s):
            return Result.TEMPORARILY_REJECTED
        self._set_mode(Mode.LAND)
        return Result.ACCEPTED

    def rtl(self, now_s: float) -> Result:
        if not self.ready(now_s):
            return Result.TEMPORARILY_REJECTED
        self._set_mode(Mode.RTL)
        return Result.ACCEPTED

    def goto(self, now_s: float, target_ned: F64, speed_m_s: float) -> Result:
        """Fly to ``target_ned`` and hold there (DO_REPOSITION)."""
        if not self.armed or self.on_ground:
            return Result.DENIED if self.flavour is Flavour.PX4 else Result.FAILED
        if self.flavour is Flavour.PX4:
            self._set_mode(Mode.HOLD)
        elif self.mode is not Mode.GUIDED:
            return Result.FAILED
        else:
            self.setpoint = Setpoint(target_ned.copy(), np.full(3, np.nan), np.zeros(3))
            self.setpoint_at_s = now_s
            return Result.ACCEPTED
        self._target = target_ned.copy()
        self._target_speed_m_s = speed_m_s
        return Result.ACCEPTED

    def set_mode(self, now_s: float, mode: Mode, variant: int | None = None) -> Result:
        """A client asks for ``mode``; refused like the autopilot would."""
        if mode is self.mode:
            self.mode_variant = variant
            return Result.ACCEPTED
        if mode is not Mode.MANUAL and not self.ready(now_s):
            return Result.TEMPORARILY_REJECTED
        if mode is Mode.OFFBOARD and not self.offboard_ready(now_s):
            return Result.TEMPORARILY_REJECTED
        if mode is Mode.TAKEOFF:
            return self.takeoff(now_s, self.params["MIS_TAKEOFF_ALT"])
        self._set_mode(mode, variant)
        if mode is Mode.GUIDED:
            self.setpoint = None
            self.guided_stopped = False
        return Result.ACCEPTED

    def set_speed(self, speed_m_s: float) -> Result:
        """DO_CHANGE_SPEED: horizontal speed for auto modes (<= 0 restores the default)."""
        self._target_speed_m_s = speed_m_s if speed_m_s > 0 else math.nan
        return Result.ACCEPTED

    def offboard_ready(self, now_s: float) -> bool:
        """PX4: setpoints have streamed at > 2 Hz for the warm-up time and are still arriving."""
        return (
            self._stream_alive(now_s)
            and now_s - self.stream_since_s >= self.timing.offboard_warmup_s - 1e-9
        )

    def _stream_alive(self, now_s: float) -> bool:
        return now_s - self.setpoint_at_s <= STREAM_GAP_S

    def external_setpoint(self, now_s: float, sp: Setpoint) -> bool:
        """A SET_POSITION_TARGET_*; returns whether the vehicle will act on it now."""
        if now_s - self.setpoint_at_s > STREAM_GAP_S:
            self.stream_since_s = now_s
        self.setpoint_at_s = now_s
        if self.flavour is Flavour.ARDUCOPTER:
            if self.mode is not Mode.GUIDED or self._takeoff_active or not self.armed:
                return False
            if self.on_ground:
                return False  # ArduCopter needs NAV_TAKEOFF to leave the ground in GUIDED
            self.guided_stopped = False
        self.setpoint = sp
        if self.mode in (Mode.OFFBOARD, Mode.GUIDED):
            self._apply_setpoint(sp)
            return True
        return False

    # ------------------------------------------------------------- the loop
    def update(self, now_s: float) -> None:
        """Advance timers and transitions, and write this vehicle's physics inputs."""
        ph, i = self.phys, self.i
        if self.armed:
            self._watch_ground(now_s)
        ph.armed[i] = self.armed
        if self.mode is Mode.OFFBOARD and now_s - self.setpoint_at_s > self.params["COM_OF_LOSS_T"]:
            self.failsafe = "offboard setpoints lost"
            log.warning("vehicle %d: offboard lost, holding", i)
            self._set_mode(Mode.LAND if self.params["COM_OBL_RC_ACT"] == 4 else Mode.HOLD)
        if self._takeoff_active:
            self._run_takeoff()
        elif self.mode is Mode.LAND:
            self._run_land()
        elif self.mode is Mode.RTL:
            self._run_rtl()
        elif self.mode is Mode.GUIDED:
            self._run_guided(now_s)
        elif self.mode is Mode.OFFBOARD:
            if self.setpoint is not None:
                self._apply_setpoint(self.setpoint)
            self._limits(auto=False)
        else:
            self._hold_target()

    def _watch_ground(self, now_s: float) -> None:
        if not self.on_ground:
            self.flown_since_arm = True
            self.ground_since_s = now_s
            return
        if self._takeoff_active:
            self.ground_since_s = now_s
            return
        if self.flown_since_arm:
            self._landing = False
            if self.flavour is Flavour.PX4:
                delay = self.params["COM_DISARM_LAND"]
            else:
                delay = self.timing.ardu_land_disarm_s
        else:
            delay = (
                self.params["COM_DISARM_PRFLT"]
                if self.flavour is Flavour.PX4
                else self.params["DISARM_DELAY"]
            )
        if delay > 0 and now_s - self.ground_since_s >= delay:
            self.disarm(now_s, force=True, why="auto-disarm on the ground")

    # ------------------------------------------------------------ behaviours
    def _set_mode(self, mode: Mode, variant: int | None = None) -> None:
        ph, i = self.phys, self.i
        if mode is not self.mode:
            log.info("vehicle %d: mode %s -> %s", i, self.mode.name, mode.name)
        self.mode = mode
        self.mode_variant = variant
        self._takeoff_active = False
        self._landing = mode in (Mode.LAND,)
        self._target_speed_m_s = math.nan
        if mode is Mode.RTL:
            self._rtl_phase = 0
        # Hold where we are (PX4 and ArduCopter both brake and hold on a mode change).
        self._target = ph.pos[i].copy()
        if mode is Mode.LAND or self.on_ground:
            self._target[2] = ph.pos[i, 2]

    def _hold_target(self) -> None:
        ph, i = self.phys, self.i
        if self.on_ground and self.armed and not self._takeoff_active:
            # Idle on the ground: keep pressing down, no horizontal motion.
            ph.pos_sp[i] = (np.nan, np.nan, np.nan)
            ph.vel_sp[i] = (0.0, 0.0, 0.5)
        else:
            ph.pos_sp[i] = self._target
            ph.vel_sp[i] = np.nan
        ph.acc_sp[i] = 0.0
        ph.yaw_rate_sp[i] = np.nan
        self._limits(auto=True)

    def _run_takeoff(self) -> None:
        ph, i = self.phys, self.i
        ph.pos_sp[i] = self._target
        ph.vel_sp[i] = np.nan
        ph.acc_sp[i] = 0.0
        self._limits(auto=True, climb=self._takeoff_speed())
        if not self.armed:
            return
        if abs(ph.pos[i, 2] - self._target[2]) < REACHED_M:
            self._takeoff_active = False
            log.info("vehicle %d: takeoff complete at %.1f m", i, self.height_m())
            if self.flavour is Flavour.PX4:
                target = self._target.copy()
                self._set_mode(Mode.HOLD)
                self._target = target
            else:
                self.setpoint = Setpoint(self._target.copy(), np.full(3, np.nan), np.zeros(3))

    def _takeoff_speed(self) -> float:
        if self.flavour is Flavour.PX4:
            return min(self.params["MPC_TKO_SPEED"], self.params["MPC_Z_VEL_MAX_UP"])
        return self.params["WPNAV_SPEED_UP"] / 100.0

    def _run_land(self) -> None:
        ph, i = self.phys, self.i
        ph.pos_sp[i] = (self._target[0], self._target[1], np.nan)
        ph.vel_sp[i] = (np.nan, np.nan, self._land_speed())
        ph.acc_sp[i] = 0.0
        self._landing = not self.on_ground
        self._limits(auto=True)

    def _land_speed(self) -> float:
        h = self.height_m()
        if self.flavour is Flavour.PX4:
            slow, fast = self.params["MPC_LAND_SPEED"], self.params["MPC_Z_VEL_MAX_DN"]
            alt1, alt2 = self.params["MPC_LAND_ALT1"], self.params["MPC_LAND_ALT2"]
        else:
            slow, fast = self.params["LAND_SPEED"] / 100.0, self.params["WPNAV_SPEED_DN"] / 100.0
            alt1, alt2 = 10.0, 10.0
        if h >= alt1:
            return fast
        if h <= alt2 or alt1 <= alt2:
            return slow
        return slow + (fast - slow) * (h - alt2) / (alt1 - alt2)

    def _run_rtl(self) -> None:
        ph, i = self.phys, self.i
        if self.flavour is Flavour.PX4:
            rtl_alt = self.params["RTL_RETURN_ALT"]
        else:
            rtl_alt = self.params["RTL_ALT"] / 100.0
        home = self.home_ned
        pos = ph.pos[i]
        if self._rtl_phase == 0:  # climb to the return altitude if below it
            d = min(pos[2], home[2] - rtl_alt)
            self._target[2] = d
            if abs(pos[2] - d) < REACHED_M * 2:
                self._rtl_phase = 1
                self._target = np.array([home[0], home[1], d])
        elif self._rtl_phase == 1 and float(np.hypot(*(pos[:2] - home[:2]))) < 0.5:
            self._rtl_phase = 2
            self._target = np.array([home[0], home[1], pos[2]])
        if self._rtl_phase < 2:
            ph.pos_sp[i] = self._target
            ph.vel_sp[i] = np.nan
            self._landing = False
        else:
            ph.pos_sp[i] = (self._target[0], self._target[1], np.nan)
            ph.vel_sp[i] = (np.nan, np.nan, self._land_speed())
            self._landing = not self.on_ground
        ph.acc_sp[i] = 0.0
        self._limits(auto=True)

    def _run_guided(self, now_s: float) -> None:
        sp = self.setpoint
        if sp is None:
            self._hold_target()
            return
        if (
            not sp.uses_position
            and not self.guided_stopped
            and now_s - self.setpoint_at_s > self.params["GUID_TIMEOUT"]
        ):
            # ArduCopter: velocity/accel targets time out; the vehicle stops, stays in GUIDED.
            self.guided_stopped = True
            log.info("vehicle %d: guided setpoint timeout, stopping", self.i)
        if self.guided_stopped:
            stop = Setpoint(np.full(3, np.nan), np.zeros(3), np.zeros(3), yaw_rate=0.0)
            self._apply_setpoint(stop)
        else:
            self._apply_setpoint(sp)
        self._limits(auto=False)

    def _apply_setpoint(self, sp: Setpoint) -> None:
        ph, i = self.phys, self.i
        ph.pos_sp[i] = sp.pos
        ph.vel_sp[i] = sp.vel
        ph.acc_sp[i] = np.nan_to_num(sp.acc)
        ph.yaw_sp[i] = sp.yaw
        ph.yaw_rate_sp[i] = sp.yaw_rate

    def _limits(self, *, auto: bool, climb: float | None = None) -> None:
        ph, i, p = self.phys, self.i, self.params
        if self.flavour is Flavour.PX4:
            vxy = p["MPC_XY_VEL_MAX"]
            if auto:
                vxy = min(vxy, p["MPC_XY_CRUISE"])
            up, dn = p["MPC_Z_VEL_MAX_UP"], p["MPC_Z_VEL_MAX_DN"]
            axy, aup, adn = p["MPC_ACC_HOR"], p["MPC_ACC_UP_MAX"], p["MPC_ACC_DOWN_MAX"]
        else:
            vxy = p["WPNAV_SPEED"] / 100.0
            up, dn = p["WPNAV_SPEED_UP"] / 100.0, p["WPNAV_SPEED_DN"] / 100.0
            axy, aup = p["WPNAV_ACCEL"] / 100.0, p["PILOT_ACCEL_Z"] / 100.0
            adn = aup
        if math.isfinite(self._target_speed_m_s) and self._target_speed_m_s > 0:
            vxy = min(vxy, self._target_speed_m_s)
        if self._landing or self.mode is Mode.LAND:
            dn = max(dn, self._land_speed())
        ph.v_xy_max[i] = vxy
        ph.v_up_max[i] = up if climb is None else climb
        ph.v_dn_max[i] = dn
        ph.a_xy_max[i], ph.a_up_max[i], ph.a_dn_max[i] = axy, aup, adn
