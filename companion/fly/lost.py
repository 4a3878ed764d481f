"""Where a vehicle that went silent can be: what its autopilot does when setpoints stop (pure).

A vehicle whose companion died keeps flying on its autopilot's last setpoint until the
autopilot's own timeout, and then brakes:

- ArduCopter GUIDED keeps the last velocity *and* acceleration target for GUID_TIMEOUT (3 s);
  its shaper integrates the acceleration into the target velocity, so the vehicle keeps
  speeding up, then it stops (SITL: 2.8 -> 3.9 m/s, stopped 15 m on, 5.5 s after the kill);
- PX4 OFFBOARD keeps the last setpoint for COM_OF_LOSS_T (1 s), then its failsafe brakes
  (SITL: 4-6 m on) and, by default, returns home.

The others treat it as a ball moving along that prediction and stopping where the vehicle
would stop, with a radius that grows with the prediction's spread and the state's age. The
return flight of PX4's default failsafe (COM_OBL_RC_ACT) is not predicted: docs/companion.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.core.types import FloatArray

STEP_S = 0.1


@dataclass(frozen=True, slots=True)
class CoastModel:
    """coast_s: how long the autopilot keeps the last setpoint; keeps_acceleration: whether
    it goes on applying the last acceleration (ArduCopter) or only the velocity (PX4);
    brake_m_s2: the deceleration it stops with (conservative: half its limit)."""

    coast_s: float
    keeps_acceleration: bool
    brake_m_s2: float

    @classmethod
    def for_autopilot(cls, name: str, a_max_m_s2: float) -> CoastModel:
        if name == "px4":
            return cls(coast_s=1.0, keeps_acceleration=False, brake_m_s2=0.5 * a_max_m_s2)
        return cls(coast_s=3.0, keeps_acceleration=True, brake_m_s2=0.5 * a_max_m_s2)


@dataclass(frozen=True, slots=True)
class LostTrack:
    """The predicted positions (K, 3) every STEP_S from the last state until it stops."""

    q_m: FloatArray

    def at(self, age_s: float) -> FloatArray:
        k = min(max(age_s, 0.0) / STEP_S, self.q_m.shape[0] - 1.0)
        k0 = int(k)
        k1 = min(k0 + 1, self.q_m.shape[0] - 1)
        w = k - k0
        out: FloatArray = (1.0 - w) * self.q_m[k0] + w * self.q_m[k1]
        return out

    @property
    def stop_m(self) -> FloatArray:
        out: FloatArray = self.q_m[-1]
        return out


def predict(
    q_m: FloatArray,
    v_m_s: FloatArray,
    a_m_s2: FloatArray | None,
    model: CoastModel,
    v_max_m_s: float,
) -> LostTrack:
    """The track of a vehicle last seen at ``q_m, v_m_s`` commanding ``a_m_s2``."""
    q = np.asarray(q_m, dtype=float).copy()
    v = np.asarray(v_m_s, dtype=float).copy()
    a = np.zeros(3) if a_m_s2 is None or not model.keeps_acceleration else np.asarray(a_m_s2)
    pts = [q.copy()]
    t = 0.0
    while t < model.coast_s - 1e-9:
        v = v + a * STEP_S
        speed = float(np.linalg.norm(v))
        if speed > v_max_m_s:
            v *= v_max_m_s / speed
        q = q + v * STEP_S
        pts.append(q.copy())
        t += STEP_S
    speed = float(np.linalg.norm(v))
    while speed > 1e-6:
        dv = min(speed, model.brake_m_s2 * STEP_S)
        v_next = v * (1.0 - dv / speed)
        q = q + 0.5 * (v + v_next) * STEP_S
        v, speed = v_next, speed - dv
        pts.append(q.copy())
    return LostTrack(np.asarray(pts))


def lost_ball(
    track: LostTrack,
    age_s: float,
    *,
    vehicle_radius_m: float,
    growth_m_s: float,
    radius_max_m: float,
) -> tuple[FloatArray, float]:
    """Centre and radius of the ball that holds the silent vehicle ``age_s`` after its last
    state: on the prediction, widened by a quarter of the distance predicted so far (the
    prediction's error) and by ``growth_m_s`` per second of age."""
    centre = track.at(age_s)
    spread = 0.25 * float(np.linalg.norm(centre - track.q_m[0]))
    radius = vehicle_radius_m + spread + growth_m_s * max(age_s, 0.0)
    return centre, min(radius, radius_max_m)
