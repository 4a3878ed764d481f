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

from .fence_items import inside_polygon
from .params import ParamStore
from .physics import F64, Physics

log = logging.getLogger(__name__)

#: A setpoint stream counts as alive while setpoints arrive at least this often [s] (> 2 Hz).
STREAM_GAP_S = 0.5
#: Takeoff / goto counts as reached within this distance [m].
REACHED_M = 0.15
#: PX4's hold point leads the braking distance by this much travel time (its navigator's
#: jerk delay, 0.6 MPC_JERK_AUTO / MPC_JERK_AUTO) [s].
PX4_HOLD_BRAKE_DELAY_S = 0.6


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
    # EKF origin set (positions reported, guided modes possible) [s]; NaN = at ``boot_s``.
    origin_s: float = math.nan
    # Setpoint stream age needed before OFFBOARD is accepted. PX4's commander accepts as soon as
    # the last setpoint is recent (offboard_control_mode within its timeout), so 0 by default.
    offboard_warmup_s: float = 0.0
    ardu_land_disarm_s: float = 1.0  # ArduCopter disarms this long after touching down
    # ArduCopter: an RC_CHANNELS_OVERRIDE counts this long (RC_OVERRIDE_TIME) [s]
    rc_override_s: float = 3.0

    @property
    def origin_at_s(self) -> float:
        return self.boot_s if math.isnan(self.origin_s) else min(self.origin_s, self.boot_s)


#: ArduCopter's throttle with no RC at all (SITL's RC input rests at 1000) [PWM us]
THROTTLE_NO_RC = 1000.0


@dataclass
class Vehicle:
    """The autopilot of vehicle ``i`` (row ``i`` of ``phys``)."""

    i: int
    flavour: Flavour
    params: ParamStore
    phys: Physics
    timing: Timing = field(default_factory=Timing)
    #: ``firmware`` fidelity: failsafes, holds and limits as the real autopilot
    firmware: bool = False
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
    #: what happened since the last ``drain_events`` (personality-neutral keys, see EVENTS)
    events: list[str] = field(default_factory=list)
    #: ArduCopter LOITER / POSHOLD / ALT_HOLD: the climb rate follows the throttle stick
    follows_throttle: bool = False
    throttle_pwm: float = THROTTLE_NO_RC
    throttle_at_s: float = -math.inf
    #: the fence the vehicle is outside of ("" inside, or no fence), see ``_watch_fence``
    fence_breach: str = ""
    fence_breaches: int = 0
    #: the uploaded fence polygon (sim_bridge.fence_items): (K, 2) local (north, east) [m]
    fence_polygon: F64 | None = None
    _booted: int = 0
    _failsafe_mode: Mode | None = None
    _failsafe_at_s: float = math.inf
    _airborne: bool = False
    _target: F64 = field(default_factory=lambda: np.zeros(3))
    _target_speed_m_s: float = math.nan
    _rtl_phase: int = 0
    _takeoff_active: bool = False
    _landing: bool = False
    #: the take-off levels off this far below the commanded height (real autopilots stop
    #: 0.1-0.3 m short; a model option, 0 by default) [m]
    takeoff_short_m: float = 0.0

    def __post_init__(self) -> None:
        self.home_ned = self.phys.pos[self.i].copy()
        self._target = self.home_ned.copy()
        self.mode = Mode.HOLD if self.flavour is Flavour.PX4 else Mode.MANUAL

    # ----------------------------------------------------------------- state
    def ready(self, now_s: float) -> bool:
        """GPS fix, EKF origin and home are available, pre-arm checks pass (boot complete)."""
        return now_s >= self.timing.boot_s

    def origin_set(self, now_s: float) -> bool:
        """The EKF origin is set: local positions exist (ArduCopter: ~18 s, before arming)."""
        return now_s >= self.timing.origin_at_s

    @property
    def pos(self) -> F64:
        """Estimated local NED position [m] (the truth plus the estimator error)."""
        return self.phys.est_pos(self.i)

    def drain_events(self) -> list[str]:
        out, self.events = self.events, []
        return out

    def throttle(self, now_s: float, pwm: float) -> None:
        """RC_CHANNELS_OVERRIDE of the throttle channel (0 / 65535: released)."""
        if 800.0 <= pwm <= 2200.0:
            self.throttle_pwm = pwm
            self.throttle_at_s = now_s
        else:
            self.throttle_at_s = -math.inf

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
                if self.firmware:
                    self.events.append("prearm_wait")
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
        self.events.append("armed")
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
        self.events.append("disarmed")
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
        climb = max(height_m - self.takeoff_short_m, min(height_m, 0.5))
        self._target = np.array([xy[0], xy[1], self.home_ned[2] - climb])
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
        self._failsafe_mode = None
        if mode is self.mode:
            self.mode_variant = variant
            return Result.ACCEPTED
        if mode is not Mode.MANUAL and not self._modes_ready(now_s):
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

    def _modes_ready(self, now_s: float) -> bool:
        # ArduCopter allows position modes once the EKF has an origin, before it is armable.
        if self.firmware and self.flavour is Flavour.ARDUCOPTER:
            return self.origin_set(now_s)
        return self.ready(now_s)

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
        if self._booted < 2:
            self._watch_boot(now_s)
        if self.armed:
            self._watch_ground(now_s)
            self._watch_fence(now_s)
        ph.armed[i] = self.armed
        ph.direct_sp[i] = self.firmware and self.mode is Mode.OFFBOARD
        if self.mode is Mode.OFFBOARD and now_s - self.setpoint_at_s > self.params["COM_OF_LOSS_T"]:
            self.failsafe = "offboard setpoints lost"
            self.events.append("offboard_lost")
            self._offboard_lost(now_s)
        if self._failsafe_mode is not None and now_s >= self._failsafe_at_s:
            mode, self._failsafe_mode = self._failsafe_mode, None
            if self.mode is Mode.HOLD and self.armed:
                self.events.append("failsafe_action")
                self._set_mode(mode)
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
            self._hold_target(now_s)

    def _watch_boot(self, now_s: float) -> None:
        if self._booted == 0 and self.origin_set(now_s):
            self._booted = 1
            self.events.append("origin_set")
        if self._booted == 1 and self.ready(now_s):
            self._booted = 2
            self.events.append("ready")

    def _offboard_lost(self, now_s: float) -> None:
        """PX4 COM_OBL_RC_ACT after COM_OF_LOSS_T without offboard setpoints."""
        act = int(self.params["COM_OBL_RC_ACT"])
        if not self.firmware:
            log.warning("vehicle %d: offboard lost, holding", self.i)
            self._set_mode(Mode.LAND if act == 4 else Mode.HOLD)
            return
        # 0 Position, 1 Altitude, 2 Manual need RC: without it PX4 falls back to Return.
        if act in (6, 7):
            log.warning("vehicle %d: offboard lost, terminating", self.i)
            self.disarm(now_s, force=True, why="offboard loss: terminate")
            self._set_mode(Mode.HOLD)
            return
        mode = {4: Mode.LAND, 5: Mode.HOLD}.get(act, Mode.RTL)
        log.warning("vehicle %d: offboard lost, Hold, then %s", self.i, mode.name)
        self._set_mode(Mode.HOLD)
        # PX4 holds for COM_FAIL_ACT_T ("entering Hold for 5 seconds"), then acts.
        self._failsafe_mode = mode
        self._failsafe_at_s = now_s + self.params["COM_FAIL_ACT_T"]

    def _outside_fence(self) -> str:
        """Which of the autopilot's fences the vehicle is outside of: the cylinder around
        home (ArduCopter FENCE_* circle and max altitude, PX4 GF_MAX_HOR_DIST /
        GF_MAX_VER_DIST) and the uploaded inclusion polygon (ArduCopter with FENCE_TYPE's
        polygon bit 4; PX4 whenever one is uploaded), tested horizontally."""
        p = self.params.values
        d = self.pos - self.home_ned
        horizontal, up = float(np.hypot(d[0], d[1])), float(-d[2])
        poly = self.fence_polygon
        out_of_polygon = poly is not None and not inside_polygon(
            poly, float(self.pos[0]), float(self.pos[1])
        )
        if self.flavour is Flavour.ARDUCOPTER:
            if not p["FENCE_ENABLE"]:
                return ""
            kind = int(p["FENCE_TYPE"])
            if kind & 2 and horizontal > p["FENCE_RADIUS"]:
                return "Circle"
            if kind & 1 and up > p["FENCE_ALT_MAX"]:
                return "Max Alt"
            if kind & 4 and out_of_polygon:
                return "Polygon"
            return ""
        if p["GF_ACTION"] == 0:
            return ""
        if 0 < p["GF_MAX_HOR_DIST"] < horizontal:
            return "max distance from home"
        if 0 < p["GF_MAX_VER_DIST"] < up:
            return "max altitude above home"
        if out_of_polygon:
            return "outside the fence polygon"
        return ""

    def _watch_fence(self, now_s: float) -> None:
        """Armed and in the air: a new breach takes the fence action once (as both autopilots:
        the pilot may fly back in); back inside clears it."""
        if self.on_ground:
            return
        what = self._outside_fence()
        if not what or self.fence_breach:
            if not what and self.fence_breach:
                self.fence_breach = ""
                self.events.append("fence_clear")
            return
        self.fence_breach = what
        self.fence_breaches += 1
        self.failsafe = f"geofence: {what}"
        self.events.append("fence_breach")
        p = self.params.values
        if self.flavour is Flavour.ARDUCOPTER:
            act = int(p["FENCE_ACTION"])
            mode = {0: None, 2: Mode.LAND, 4: Mode.HOLD}.get(act, Mode.RTL)
        else:
            act = int(p["GF_ACTION"])
            if act == 4:
                log.warning("vehicle %d: geofence %s: terminating", self.i, what)
                self.disarm(now_s, force=True, why="geofence: terminate")
                return
            mode = {1: None, 2: Mode.HOLD, 3: Mode.RTL, 5: Mode.LAND}.get(act)
        log.warning("vehicle %d: geofence breach (%s): %s", self.i, what,
                    mode.name if mode else "report only")  # fmt: skip
        if mode is not None:
            self._failsafe_mode = None
            self._set_mode(mode)

    def _watch_ground(self, now_s: float) -> None:
        if not self.on_ground:
            if not self._airborne:
                self._airborne = True
                self.events.append("takeoff_detected")
            self.flown_since_arm = True
            self.ground_since_s = now_s
            return
        if self._takeoff_active:
            self.ground_since_s = now_s
            return
        if self.flown_since_arm:
            if self._airborne:
                self._airborne = False
                self.events.append("landed")
            self._landing = False
            if self.flavour is Flavour.PX4:
                delay = self.params["COM_DISARM_LAND"]
            elif self.firmware and self.mode not in (Mode.LAND, Mode.RTL):
                delay = self.params["DISARM_DELAY"]  # landed with the throttle low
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
        i = self.i
        if mode is not self.mode:
            log.info("vehicle %d: mode %s -> %s", i, self.mode.name, mode.name)
        self.mode = mode
        self.mode_variant = variant
        self.follows_throttle = False
        self._takeoff_active = False
        self._landing = mode in (Mode.LAND,)
        self._target_speed_m_s = math.nan
        if mode is Mode.RTL:
            self._rtl_phase = 0
        # Hold where we are (PX4 and ArduCopter both brake and hold on a mode change).
        here = self.pos
        self._target = here.copy()
        if self.firmware and not self.on_ground:
            # Real firmware brakes and holds where it comes to rest, not where it was.
            self._target += self._stopping_offset()
        if mode is Mode.LAND or self.on_ground:
            self._target[2] = here[2]

    def _stopping_offset(self) -> F64:
        """Distance to come to rest from the current (estimated) velocity [m] (NED).

        PX4's hold (navigator Loiter) projects its point ahead along the course by the
        braking distance of its jerk-limited trajectory, v (v / (2 MPC_ACC_HOR) + 0.6 s),
        at the current altitude, so it does not overshoot and come back; the other modes
        (and ArduCopter's) stop at v^2 / (2 a) on each axis."""
        ph, i = self.phys, self.i
        v = ph.vel[i] + ph.vel_err[i]
        if self.flavour is Flavour.PX4 and self.mode is Mode.HOLD:
            vxy = np.array([v[0], v[1], 0.0])
            speed = float(np.linalg.norm(vxy))
            a = max(float(self.params["MPC_ACC_HOR"]), 0.5)
            hold: F64 = vxy * (speed / (2.0 * a) + PX4_HOLD_BRAKE_DELAY_S)
            return hold
        axy = max(float(ph.a_xy_max[i]), 0.5)
        az = max(float(min(ph.a_up_max[i], ph.a_dn_max[i])), 0.5)
        out: F64 = np.array([v[0] * abs(v[0]), v[1] * abs(v[1]), v[2] * abs(v[2])])
        out /= 2.0 * np.array([axy, axy, az])
        return out

    def _pilot_climb_down_m_s(self, now_s: float) -> float:
        """Downward speed the throttle asks for (ArduCopter get_pilot_desired_climb_rate)."""
        p = self.params
        pwm = self.throttle_pwm
        if now_s - self.throttle_at_s > self.timing.rc_override_s:
            pwm = THROTTLE_NO_RC
        up = p["PILOT_SPEED_UP"] / 100.0
        dn = p["PILOT_SPEED_DN"] / 100.0 or up
        mid, dz, lo, hi = 1500.0, p["THR_DZ"], 1000.0, 2000.0
        top, bottom = mid + dz / 2.0, mid - dz / 2.0
        if pwm < bottom:
            return dn * min(1.0, (bottom - pwm) / (bottom - lo))
        if pwm > top:
            return -up * min(1.0, (pwm - top) / (hi - top))
        return 0.0

    def _hold_target(self, now_s: float) -> None:
        ph, i = self.phys, self.i
        if self.on_ground and self.armed and not self._takeoff_active:
            # Idle on the ground: keep pressing down, no horizontal motion.
            ph.pos_sp[i] = (np.nan, np.nan, np.nan)
            ph.vel_sp[i] = (0.0, 0.0, 0.5)
        elif self.follows_throttle:
            # ArduCopter LOITER / POSHOLD / ALT_HOLD: hold x/y, climb at the stick's rate.
            ph.pos_sp[i] = (self._target[0], self._target[1], np.nan)
            ph.vel_sp[i] = (np.nan, np.nan, self._pilot_climb_down_m_s(now_s))
            self._target[2] = self.pos[2]
            self._landing = ph.vel_sp[i, 2] > 0.0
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
        if abs(self.pos[2] - self._target[2]) < REACHED_M:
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
        pos = self.pos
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
            self._hold_target(now_s)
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
        acc = ph.acc_sp[i]
        acc[:] = sp.acc
        acc[np.isnan(acc)] = 0.0  # not commanded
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
            if self.firmware and self.follows_throttle:
                up = p["PILOT_SPEED_UP"] / 100.0
                dn = p["PILOT_SPEED_DN"] / 100.0 or up
            elif self.firmware:  # GUIDED / auto modes: AC_WPNav's vertical acceleration
                aup = adn = p["WPNAV_ACCEL_Z"] / 100.0
        if math.isfinite(self._target_speed_m_s) and self._target_speed_m_s > 0:
            vxy = min(vxy, self._target_speed_m_s)
        if self._landing or self.mode is Mode.LAND:
            dn = max(dn, self._land_speed())
        ph.v_xy_max[i] = vxy
        ph.v_up_max[i] = up if climb is None else climb
        ph.v_dn_max[i] = dn
        ph.a_xy_max[i], ph.a_up_max[i], ph.a_dn_max[i] = axy, aup, adn
