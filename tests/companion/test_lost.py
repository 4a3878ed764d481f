"""Where a silent vehicle is predicted to be (companion/fly/lost.py), against what SITL did."""

from __future__ import annotations

import numpy as np
import pytest

from companion.fly.lost import STEP_S, CoastModel, lost_ball, predict


def test_arducopter_keeps_its_last_acceleration_for_guid_timeout_then_stops() -> None:
    # ArduCopter SITL (tests/sitl/test_lost_vehicle.py): killed at 2.76 m/s while speeding up
    # at about 0.38 m/s^2, it reached 3.9 m/s and stopped 14.7-15.0 m on
    model = CoastModel.for_autopilot("ardupilot", a_max_m_s2=2.0)
    track = predict(np.zeros(3), np.array([2.76, 0.0, 0.0]), np.array([0.38, 0, 0]), model, 5.0)
    stop = float(track.stop_m[0])
    assert 13.0 <= stop <= 20.0, "covers where the real vehicle stopped, not much more"
    assert np.allclose(track.stop_m[1:], 0.0)
    assert track.at(0.0)[0] == 0.0
    assert track.at(3.0)[0] == pytest.approx(2.76 * 3 + 0.5 * 0.38 * 9, rel=0.05)
    assert track.at(1e3)[0] == stop


def test_px4_brakes_after_com_of_loss_t() -> None:
    model = CoastModel.for_autopilot("px4", a_max_m_s2=2.0)
    track = predict(np.zeros(3), np.array([3.0, 0.0, 0.0]), np.array([0.5, 0, 0]), model, 5.0)
    # 1 s at 3 m/s (the acceleration is not kept), then 3^2 / (2 * 1) = 4.5 m of braking
    assert float(track.stop_m[0]) == pytest.approx(3.0 + 4.5, abs=0.2)


def test_the_ball_grows_with_the_age_and_the_distance_predicted() -> None:
    model = CoastModel.for_autopilot("px4", a_max_m_s2=2.0)
    track = predict(np.zeros(3), np.array([3.0, 0.0, 0.0]), None, model, 5.0)
    kw = {"vehicle_radius_m": 0.5, "growth_m_s": 0.2, "radius_max_m": 10.0}
    c0, r0 = lost_ball(track, 0.0, **kw)
    c5, r5 = lost_ball(track, 5.0, **kw)
    assert r0 == 0.5 and np.allclose(c0, 0.0)
    assert r5 == pytest.approx(0.5 + 0.25 * float(c5[0]) + 1.0)
    assert lost_ball(track, 1e3, **kw)[1] == 10.0


def test_px4_then_flies_home_at_its_altitude_and_lands_there() -> None:
    # PX4 SITL: after braking, COM_OBL_RC_ACT's default (RTL) flew the killed F1 back at 10 m to
    # its home 8 m behind its start, through where F2 flew, and landed it there at 0.7-1.2 m/s
    model = CoastModel.for_autopilot("px4", a_max_m_s2=2.0, v_max_m_s=3.0)
    track = predict(
        np.array([0.0, 0.0, 10.0]), np.array([3.0, 0.0, 0.0]), None, model, 3.0,
        home_m=np.array([-8.0, 0.0, 10.0]),
    )  # fmt: skip
    assert np.allclose(track.stop_m, [-8.0, 0.0, 0.0])  # on the ground below its start
    assert float(track.q_m[:, 0].max()) == pytest.approx(7.5, abs=0.2)
    over_home = np.flatnonzero(np.linalg.norm(track.q_m - [-8.0, 0.0, 10.0], axis=1) < 1e-6)
    assert over_home.size == 1  # back at its altitude before it descends
    assert track.flown(over_home[0] * STEP_S) == pytest.approx(7.5 + 15.5, abs=0.3)
    assert track.flown(1e3) == pytest.approx(7.5 + 15.5 + 10.0, abs=0.3)
    # 10 m down at 0.8 m/s
    assert (track.q_m.shape[0] - 1 - over_home[0]) * STEP_S == pytest.approx(10.0 / 0.8, abs=0.2)


def test_arducopter_stays_where_it_stopped() -> None:
    model = CoastModel.for_autopilot("arducopter", a_max_m_s2=2.0)
    track = predict(
        np.array([0.0, 0.0, 10.0]), np.array([3.0, 0.0, 0.0]), None, model, 5.0,
        home_m=np.array([-8.0, 0.0, 10.0]),
    )  # fmt: skip
    assert track.stop_m[0] > 0.0 and track.stop_m[2] == pytest.approx(10.0)
