"""Where a vehicle that went silent can be: what its autopilot does when setpoints stop (pure).

A vehicle whose companion died keeps flying on its autopilot's last setpoint until the
autopilot's own timeout, and then brakes:

- ArduCopter GUIDED keeps the last velocity *and* acceleration target for GUID_TIMEOUT (3 s);
  its shaper integrates the acceleration into the target velocity, so the vehicle keeps
  speeding up, then it stops (SITL: 2.8 -> 3.9 m/s, stopped 15 m on, 5.5 s after the kill);
- PX4 OFFBOARD keeps the last setpoint for COM_OF_LOSS_T (1 s), then its failsafe brakes
  (SITL: 4-6 m on) and, by default (COM_OBL_RC_ACT), returns home: straight back at about its
  altitude, through where the formation behind it flies (SITL: F2 came 1.9 m from it), and
  lands there (SITL: 1.2 m/s down to 10 m, 0.7-0.9 m/s below). A ball left hanging at the
  return altitude sent a follower under it, into the landing vehicle (SITL: 1.1 m).

The others treat it as a ball moving along that prediction (home: its mission start), with a
radius that grows with the distance predicted and the state's age.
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
    return_m_s: float = 0.0  # then flies home at this speed (PX4's RTL), 0: stays
    land_m_s: float = 0.0  # and lands there at this speed, down to the ground (z = 0)

    @classmethod
    def for_autopilot(cls, name: str, a_max_m_s2: float, v_max_m_s: float = 5.0) -> CoastModel:
        if name == "px4":  # RTL at MPC_XY_CRUISE (5 m/s) or the mission's limit
            return cls(1.0, False, 0.5 * a_max_m_s2, return_m_s=min(5.0, v_max_m_s), land_m_s=0.8)
        return cls(coast_s=3.0, keeps_acceleration=True, brake_m_s2=0.5 * a_max_m_s2)


@dataclass(frozen=True, slots=True)
class LostTrack:
    """The predicted positions (K, 3) every STEP_S from the last state until it stops, and
    the path length flown to each (K,)."""

    q_m: FloatArray
    path_m: FloatArray

    def at(self, age_s: float) -> FloatArray:
        k = min(max(age_s, 0.0) / STEP_S, self.q_m.shape[0] - 1.0)
        k0 = int(k)
        k1 = min(k0 + 1, self.q_m.shape[0] - 1)
        w = k - k0
        out: FloatArray = (1.0 - w) * self.q_m[k0] + w * self.q_m[k1]
        return out

    def flown(self, age_s: float) -> float:
        k = min(max(age_s, 0.0) / STEP_S, self.q_m.shape[0] - 1.0)
        return float(np.interp(k, np.arange(self.path_m.size), self.path_m))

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
    home_m: FloatArray | None = None,
) -> LostTrack:
    """The track of a vehicle last seen at ``q_m, v_m_s`` commanding ``a_m_s2``, returning to
    above ``home_m`` and landing there (the mission's ground, z = 0) when the model says its
    autopilot does."""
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
    if home_m is not None and model.return_m_s > 0.0:
        home = np.array([home_m[0], home_m[1], q[2]])  # back at about its altitude
        step = model.return_m_s * STEP_S
        while float(np.linalg.norm(home - q)) > step:
            q = q + (home - q) / float(np.linalg.norm(home - q)) * step
            pts.append(q.copy())
        pts.append(home)
        q = home
        if model.land_m_s > 0.0:
            ground = np.array([home[0], home[1], 0.0])
            step = model.land_m_s * STEP_S
            while q[2] > step:
                q = q + np.array([0.0, 0.0, -step])
                pts.append(q.copy())
            pts.append(ground)
    arr = np.asarray(pts)
    path = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(arr, axis=0), axis=1))])
    return LostTrack(arr, path)


def lost_ball(
    track: LostTrack,
    age_s: float,
    *,
    vehicle_radius_m: float,
    growth_m_s: float,
    radius_max_m: float,
) -> tuple[FloatArray, float]:
    """Centre and radius of the ball that holds the silent vehicle ``age_s`` after its last
    state: on the prediction, widened by a quarter of the path predicted so far (the
    prediction's error) and by ``growth_m_s`` per second of age."""
    centre = track.at(age_s)
    spread = 0.25 * track.flown(age_s)
    radius = vehicle_radius_m + spread + growth_m_s * max(age_s, 0.0)
    return centre, min(radius, radius_max_m)
