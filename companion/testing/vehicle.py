"""A fake autopilot: a point-mass multicopter and its modes, stepped with ``step(dt)`` (pure).

Local NED at its EKF origin, which is where it stands on the ground at boot (z = 0 there,
negative up). What it does per mode, PX4's way (ArduCopter's names with ``flavour="ardupilot"``):

- disarmed: on the ground, still (booted in PX4 POSCTL / ArduCopter STABILIZE);
- take-off (PX4 AUTO.TAKEOFF; ArduCopter GUIDED after NAV_TAKEOFF): climbs at ``climb_m_s``
  to the altitude asked, slowing down over the last metres, then holds there (PX4: in
  AUTO.LOITER);
- offboard (OFFBOARD / GUIDED): follows the last velocity + acceleration setpoint through a
  first-order velocity loop (``tau_s``); a setpoint older than ``setpoint_timeout_s`` makes it
  hold (PX4's COM_OF_LOSS_T failsafe, simplified; ArduCopter brakes and stays in GUIDED);
  PX4 refuses OFFBOARD (TEMPORARILY_REJECTED) unless setpoints are streaming;
- hold (AUTO.LOITER / BRAKE): brakes to a stop;
- land (AUTO.LAND / LAND): brakes horizontally, descends at ``descent_m_s``, disarms on touch-down;
- rtl (AUTO.RTL / RTL): flies back above its boot point at ``rtl_m_s``, then lands.

Every acceleration is limited to ``a_max_m_s2`` (the whole vector scaled). Commands return a
MAV_RESULT; nothing here sleeps or reads a clock: the link (companion.testing.link) steps it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from companion.mavlink.flavour import Flavour, FlavourName

MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4
RESULT_NAMES = {
    0: "MAV_RESULT_ACCEPTED",
    1: "MAV_RESULT_TEMPORARILY_REJECTED",
    2: "MAV_RESULT_DENIED",
    3: "MAV_RESULT_UNSUPPORTED",
    4: "MAV_RESULT_FAILED",
    5: "MAV_RESULT_IN_PROGRESS",
    6: "MAV_RESULT_CANCELLED",
}

LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING = 1, 2, 3, 4

#: Parameters a fresh fake answers (PX4's defaults for the limits the companion reads,
#: ArduCopter's in cm); any other is unknown and never answered, as on a real autopilot.
PX4_PARAMS = {
    "MPC_XY_VEL_MAX": 12.0,
    "MPC_Z_VEL_MAX_UP": 3.0,
    "MPC_Z_VEL_MAX_DN": 1.5,
    "MPC_ACC_HOR": 5.0,
    "MPC_ACC_DOWN_MAX": 3.0,
    "MPC_XY_VEL_D_ACC": 0.2,
    "MPC_XY_VEL_P_ACC": 1.8,
    "MIS_TAKEOFF_ALT": 2.5,
}
ARDUPILOT_PARAMS = {
    "WPNAV_SPEED": 1000.0,
    "WPNAV_SPEED_UP": 250.0,
    "WPNAV_SPEED_DN": 150.0,
    "WPNAV_ACCEL": 250.0,
    "WPNAV_ACCEL_Z": 100.0,
}


@dataclass
class FakeVehicle:
    """One vehicle and its autopilot; ``t_s`` is its time since boot [s]."""

    flavour: FlavourName = "px4"
    climb_m_s: float = 2.5
    descent_m_s: float = 1.5
    rtl_m_s: float = 5.0
    a_max_m_s2: float = 6.0
    tau_s: float = 0.25
    setpoint_timeout_s: float = 1.0
    prearm_ok: bool = True
    t_s: float = 0.0
    pos_ned_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    vel_ned_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    armed: bool = False
    mode: str = ""
    landed_state: int = LANDED_ON_GROUND
    params: dict[str, float] = field(default_factory=dict)
    _takeoff_z: float | None = None  # NED z the take-off climbs to
    _setpoint: tuple[np.ndarray, np.ndarray, float] | None = None  # vel, acc, t_s

    def __post_init__(self) -> None:
        self.mode = self.mode or ("POSCTL" if self.flavour == "px4" else "STABILIZE")
        if not self.params:
            self.params = dict(PX4_PARAMS if self.flavour == "px4" else ARDUPILOT_PARAMS)

    @property
    def modes(self) -> Flavour:
        return Flavour(self.flavour)

    # -- commands (each returns a MAV_RESULT) ---------------------------------------------

    def arm(self) -> int:
        if not self.prearm_ok:
            return MAV_RESULT_DENIED
        self.armed = True
        return MAV_RESULT_ACCEPTED

    def takeoff(self, alt_rel_m: float) -> int:
        fl = self.modes
        if not self.armed or (fl.needs_mode_before_arm and self.mode != fl.offboard.name):
            return MAV_RESULT_DENIED
        if self.landed_state != LANDED_ON_GROUND:
            return MAV_RESULT_TEMPORARILY_REJECTED  # already flying
        self._takeoff_z = -abs(alt_rel_m)
        self.landed_state = LANDED_TAKEOFF
        if self.flavour == "px4":
            self.mode = "AUTO.TAKEOFF"
        return MAV_RESULT_ACCEPTED

    def set_mode(self, name: str) -> int:
        fl = self.modes
        known = {fl.offboard.name, fl.hold.name, fl.land.name, fl.rtl.name}
        if name not in known:
            return MAV_RESULT_UNSUPPORTED
        if name == fl.offboard.name and self.flavour == "px4" and not self._streaming():
            return MAV_RESULT_TEMPORARILY_REJECTED  # PX4 wants the setpoint stream first
        if self._takeoff_z is not None and (name != fl.offboard.name or self.flavour == "px4"):
            self._takeoff_z = None  # another mode ends a take-off (ArduCopter climbs in GUIDED)
            self.landed_state = LANDED_IN_AIR
        self.mode = name
        if name == fl.land.name and self.armed:
            self.landed_state = LANDED_LANDING
        return MAV_RESULT_ACCEPTED

    def setpoint(self, vel_ned_m_s: np.ndarray, acc_ned_m_s2: np.ndarray) -> None:
        self._setpoint = (np.asarray(vel_ned_m_s, float), np.asarray(acc_ned_m_s2, float), self.t_s)

    def _streaming(self) -> bool:
        return self._setpoint is not None and self.t_s - self._setpoint[2] <= 0.5

    # -- physics ----------------------------------------------------------------------------

    def step(self, dt: float) -> None:
        """Advance ``dt`` seconds."""
        self.t_s += dt
        if not self.armed:
            self.vel_ned_m_s = np.zeros(3)
            return
        fl, v, q = self.modes, self.vel_ned_m_s, self.pos_ned_m
        brake = -v / self.tau_s
        if self._takeoff_z is not None:
            # climb at climb_m_s, slowing down over the last metres (1 s position time constant)
            vz = -min(self.climb_m_s, max(q[2] - self._takeoff_z, 0.0) / 1.0)
            acc = (np.array([0.0, 0.0, vz]) - v) / self.tau_s
            if q[2] <= self._takeoff_z + 0.05:
                self._takeoff_z = None
                self.landed_state = LANDED_IN_AIR
                if self.mode == "AUTO.TAKEOFF":
                    self.mode = fl.hold.name
        elif self.mode == fl.offboard.name:
            sp = self._setpoint
            if sp is None or self.t_s - sp[2] > self.setpoint_timeout_s:
                acc = brake
                if self.flavour == "px4" and sp is not None:
                    self.mode = fl.hold.name  # offboard loss: PX4's failsafe
            else:
                acc = (sp[0] - v) / self.tau_s + sp[1]
        elif self.mode == fl.land.name:
            acc = (np.array([0.0, 0.0, self.descent_m_s]) - v) / self.tau_s
        elif self.mode == fl.rtl.name:
            to_home = -q[:2]
            d = float(np.linalg.norm(to_home))
            if d > 0.5:
                want = np.array([*(to_home / d * min(self.rtl_m_s, d)), 0.0])
                acc = (want - v) / self.tau_s
            else:
                self.mode = fl.land.name
                self.landed_state = LANDED_LANDING
                acc = brake
        else:  # hold, and whatever else (POSCTL with no pilot): brake to a stop
            acc = brake
        norm = float(np.linalg.norm(acc))
        if norm > self.a_max_m_s2:
            acc = acc * (self.a_max_m_s2 / norm)
        self.vel_ned_m_s = v + acc * dt
        self.pos_ned_m = q + self.vel_ned_m_s * dt
        if self.pos_ned_m[2] >= 0.0:  # the ground
            self.pos_ned_m[2] = 0.0
            self.vel_ned_m_s[2] = min(self.vel_ned_m_s[2], 0.0)
            if self.landed_state == LANDED_LANDING:
                self.armed = False
                self.landed_state = LANDED_ON_GROUND
                self.vel_ned_m_s = np.zeros(3)
        elif self.landed_state == LANDED_ON_GROUND and self.pos_ned_m[2] < -0.5:
            self.landed_state = LANDED_IN_AIR
