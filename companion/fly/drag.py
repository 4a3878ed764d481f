"""The vehicle's linear drag, measured in flight from its attitude and its acceleration (pure).

A multicopter's thrust points along its body z axis, so its attitude says what horizontal
force the thrust makes; what of it does not show up as acceleration is drag. Rotor drag is
close to linear in the airspeed (the model behind PX4's EKF2_MCOEF and SIH's SIH_KDV):
``a_h = f_h - c * v_h`` with ``c`` [1/s]. The estimate is a least-squares fit of ``c`` over
the samples taken at speed, with a forgetting time, so it follows a change of payload.

Why the companion needs it: PX4's velocity loop in OFFBOARD makes up for drag with its
integrator (MPC_XY_VEL_I_ACC), which takes seconds to build up and as long to unwind. With the
drag left to it, the vehicle cruises below the setpoint and, when the reference brakes at
the target, the wound-up integrator keeps pushing it on (4.3 m past the target on PX4 SIH,
against the ideal 2.7 m). Sent as acceleration feed-forward, ``c * v_ref`` holds the vehicle
at its reference speed with the integrator near zero, and it fades out with the reference
velocity as the vehicle brakes.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from companion.core.types import FloatArray
from companion.mavlink.types import Attitude, Kinematics

GRAVITY_M_S2 = 9.80665


@dataclass(frozen=True, slots=True)
class DragSettings:
    """min_speed_m_s: samples slower than this are not fitted (the tilt bias of a real
    airframe would dominate); window_s: the acceleration is the velocity difference over
    this window; forget_s: the fit's memory; min_evidence: the fit is used once it holds
    this much sum of v^2 dt [m^2/s] (about 3 s at 2 m/s); max_per_s: the largest believable
    coefficient; max_attitude_age_s: an older attitude is not paired with a velocity."""

    min_speed_m_s: float = 1.0
    window_s: float = 0.3
    forget_s: float = 30.0
    min_evidence: float = 12.0
    max_per_s: float = 2.0
    max_attitude_age_s: float = 0.15


class DragEstimator:
    """Fits ``a_h = f_h(attitude) - c * v_h`` on (LOCAL_POSITION_NED, ATTITUDE) pairs, in NED."""

    def __init__(self, settings: DragSettings | None = None) -> None:
        self.s = settings or DragSettings()
        self._hist: deque[tuple[float, FloatArray]] = deque()
        self._sxy = 0.0
        self._sxx = 0.0
        self._t_last: float | None = None
        self.samples = 0

    @property
    def per_s(self) -> float:
        """The drag coefficient [1/s], 0 until the fit has enough evidence."""
        if self._sxx < self.s.min_evidence:
            return 0.0
        return min(max(self._sxy / self._sxx, 0.0), self.s.max_per_s)

    @property
    def evidence(self) -> float:
        return self._sxx

    def update(self, kin: Kinematics, att: Attitude | None) -> None:
        t = kin.time_boot_s
        v = np.asarray(kin.vel_ned_m_s, dtype=float)
        if not (np.isfinite(v).all() and math.isfinite(t)):
            return
        if self._hist and t <= self._hist[-1][0]:
            if t < self._hist[-1][0] - 1.0:  # the vehicle rebooted: start over
                self._hist.clear()
            return
        self._hist.append((t, v))
        while len(self._hist) > 2 and self._hist[1][0] <= t - self.s.window_s:
            self._hist.popleft()
        t0, v0 = self._hist[0]
        span = t - t0
        if span < 0.5 * self.s.window_s or span > 2.0 * self.s.window_s:
            return
        if att is None or abs(att.time_boot_s - (t + t0) / 2.0) > self.s.max_attitude_age_s:
            return
        acc = (v - v0) / span
        vm = (v + v0) / 2.0
        speed2 = float(vm[0] ** 2 + vm[1] ** 2)
        if speed2 < self.s.min_speed_m_s**2:
            return
        f_h = thrust_horizontal_ned(att, float(acc[2]))
        if f_h is None:
            return
        drag = f_h - acc[:2]  # = c v_h: the part of the thrust that does not accelerate
        dt = 0.0 if self._t_last is None else min(t - self._t_last, 0.2)
        self._t_last = t
        if dt <= 0.0:
            return
        keep = math.exp(-dt / self.s.forget_s)
        self._sxy = keep * self._sxy + float(drag @ vm[:2]) * dt
        self._sxx = keep * self._sxx + speed2 * dt
        self.samples += 1


def thrust_horizontal_ned(att: Attitude, acc_down_m_s2: float) -> FloatArray | None:
    """The horizontal specific force [m/s^2] (north, east) of a thrust along body -z that
    makes the vertical acceleration ``acc_down_m_s2``; None when the airframe is near 90 deg."""
    cr, sr = math.cos(att.roll_rad), math.sin(att.roll_rad)
    cp, sp = math.cos(att.pitch_rad), math.sin(att.pitch_rad)
    cy, sy = math.cos(att.yaw_rad), math.sin(att.yaw_rad)
    # third column of R = Rz(yaw) Ry(pitch) Rx(roll): the body z axis in NED
    zx = cy * sp * cr + sy * sr
    zy = sy * sp * cr - cy * sr
    zz = cp * cr
    if zz < 0.3:
        return None
    thrust = (GRAVITY_M_S2 - acc_down_m_s2) / zz  # along -body z, per unit mass
    return np.array([-thrust * zx, -thrust * zy])
