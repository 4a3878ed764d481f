"""The in-flight drag estimate (companion/fly/drag.py) on a point mass with linear drag."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.fly.drag import GRAVITY_M_S2, DragEstimator, thrust_horizontal_ned
from companion.mavlink.types import Attitude, Kinematics


def attitude_for(t: float, thrust_ned: np.ndarray, yaw: float) -> Attitude:
    """The roll and pitch that point a thrust of horizontal part ``thrust_ned[:2]`` (NED) with
    the lift that holds altitude, at heading ``yaw`` (as a multicopter flies it)."""
    c, s = math.cos(yaw), math.sin(yaw)
    fwd = c * thrust_ned[0] + s * thrust_ned[1]
    right = -s * thrust_ned[0] + c * thrust_ned[1]
    lift = GRAVITY_M_S2 - thrust_ned[2]
    pitch = -math.atan2(fwd, lift)
    roll = math.atan2(right * math.cos(pitch), lift)
    return Attitude(t, roll, pitch, yaw)


def fly(drag_per_s: float, *, noise_m_s: float = 0.0, seed: int = 0) -> DragEstimator:
    """40 s of a point mass chasing a velocity that turns and changes speed, 50 Hz telemetry,
    ATTITUDE at 10 Hz; yaw faces the motion."""
    rng = np.random.default_rng(seed)
    est = DragEstimator()
    dt = 0.02
    v = np.zeros(3)
    att: Attitude | None = None
    for k in range(int(40 / dt)):
        t = k * dt
        target = np.array([4.0 * math.cos(0.1 * t), 4.0 * math.sin(0.1 * t), 0.0])
        target *= 0.6 + 0.4 * math.sin(0.3 * t) ** 2
        thrust = 1.5 * (target - v) + drag_per_s * v
        thrust[2] = 0.0
        yaw = math.atan2(v[1], v[0]) if np.hypot(v[0], v[1]) > 0.5 else 0.0
        if k % 5 == 0:
            att = attitude_for(t, thrust, yaw)
        v = v + (thrust - drag_per_s * v) * dt
        meas = v + rng.normal(0.0, noise_m_s, 3) if noise_m_s else v
        est.update(Kinematics(t, (0.0, 0.0, -30.0), tuple(meas), 0.0), att)  # type: ignore[arg-type]
    return est


@pytest.mark.parametrize("c", [0.3, 1.0])
def test_the_fit_recovers_the_drag_of_the_airframe(c: float) -> None:
    est = fly(c)
    assert est.per_s == pytest.approx(c, rel=0.1)


def test_the_fit_stands_velocity_noise_of_an_estimator() -> None:
    est = fly(1.0, noise_m_s=0.05, seed=3)
    assert est.per_s == pytest.approx(1.0, rel=0.2)


def test_no_drag_is_assumed_without_evidence() -> None:
    est = DragEstimator()
    att = Attitude(0.0, 0.0, -0.3, 0.0)
    for k in range(50):  # hovering: too slow to fit
        est.update(Kinematics(k * 0.02, (0.0, 0.0, -30.0), (0.2, 0.0, 0.0), 0.0), att)
    assert est.per_s == 0.0
    assert est.evidence == 0.0


def test_thrust_direction_follows_the_pitch_and_the_heading() -> None:
    # nose down 10 degrees, heading east: the thrust pushes east
    f = thrust_horizontal_ned(Attitude(0.0, 0.0, math.radians(-10), math.pi / 2), 0.0)
    assert f is not None
    assert f[1] == pytest.approx(GRAVITY_M_S2 * math.tan(math.radians(10)), rel=1e-6)
    assert abs(f[0]) < 1e-9
    assert thrust_horizontal_ned(Attitude(0.0, math.radians(80), 0.0, 0.0), 0.0) is None
