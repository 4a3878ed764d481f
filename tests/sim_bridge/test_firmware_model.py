"""The ``firmware`` fidelity on the pure core: shaping, PID, estimator error, holds, failsafes.

These drive ``Emulator`` objects that are never entered (no sockets, simulated time only), through
the same protocol handlers a client reaches over UDP.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from sim_bridge import replay
from sim_bridge.firmware import ARDU_ESTIMATOR, PX4_ESTIMATOR, Estimator, sqrt_controller
from sim_bridge.vehicle import Mode

DATA = Path(__file__).resolve().parents[1] / "data" / "sitl"


def _accel(f: replay.Flown, axis: int = 0) -> np.ndarray:
    return np.gradient(f.vel[:, axis], f.t_s)


def test_sqrt_controller_is_linear_near_zero_and_sqrt_beyond() -> None:
    p, lim = np.array([2.0]), np.array([5.0])
    assert sqrt_controller(np.array([0.5]), p, lim, 0.0)[0] == pytest.approx(1.0)
    # beyond linear_dist = lim / p^2 = 1.25: sqrt(2 lim (e - linear_dist / 2))
    assert sqrt_controller(np.array([-4.0]), p, lim, 0.0)[0] == pytest.approx(
        -math.sqrt(2 * 5.0 * (4.0 - 0.625))
    )


def test_ideal_fidelity_tracks_a_ramp_with_feed_forward_exactly() -> None:
    f = replay.fly("ardupilot", "ramp", "ideal")
    assert np.max(np.abs(f.vel - f.sp_vel)) < 0.06


def test_arducopter_shapes_a_velocity_step_with_wpnav_accel_and_jerk() -> None:
    f = replay.fly("ardupilot", "step")
    on = (f.t_s > 1.0) & (f.t_s < 9.0)
    acc = _accel(f)[on]
    # WPNAV_ACCEL 2.5 m/s^2 shapes the correction (the position loop adds a little on top).
    assert 2.2 < np.max(acc) < 3.5
    # Jerk-limited start: nothing much happens in the first 0.3 s, 90 % takes > 1.3 s.
    t90 = f.t_s[np.nonzero(f.vel[:, 0] > 3.6)[0][0]] - 1.0
    assert 1.3 < t90 < 2.5
    assert np.max(f.vel[:, 0]) < 4.3  # little overshoot
    # A higher WPNAV_ACCEL (PARAM_SET) is honoured: the same step is faster.
    g = replay.fly("ardupilot", "step", params={"WPNAV_ACCEL": 500.0, "PSC_JERK_XY": 10.0})
    t90_fast = g.t_s[np.nonzero(g.vel[:, 0] > 3.6)[0][0]] - 1.0
    assert t90_fast < t90 - 0.3


def test_arducopter_tracks_consistent_feed_forward_without_lag() -> None:
    f = replay.fly("ardupilot", "ramp")
    err = np.abs(f.vel[:, 0] - f.sp_vel[:, 0])
    assert np.median(err) < 0.1
    assert np.max(err) < 0.5  # the jerk at the corners of the ramp


def test_px4_offboard_is_not_shaped_but_the_pid_and_attitude_lag_show() -> None:
    f = replay.fly("px4", "step")
    on = (f.t_s > 1.0) & (f.t_s < 9.0)
    # No MPC_ACC_HOR in offboard: the PID (1.8 per m/s) accelerates above its 3 m/s^2 ...
    assert np.max(_accel(f)[on]) > 3.5
    # ... but the attitude loop and the D term delay it: not the ideal first-order loop.
    ideal = replay.fly("px4", "step", "ideal")
    k = np.nonzero(f.t_s > 1.1)[0][0]
    assert f.vel[k, 0] < ideal.vel[k, 0]
    # SIH's airframe drag: the plain velocity loop settles below the command (SITL: 3.5 of 4).
    k8 = np.nonzero(f.t_s > 8.5)[0][0]
    assert 3.2 < f.vel[k8, 0] < 3.95
    # A softer velocity P gain (PARAM_SET) is honoured.
    soft = replay.fly("px4", "step", params={"MPC_XY_VEL_P_ACC": 1.2})
    assert np.max(_accel(soft)[on]) < np.max(_accel(f)[on]) - 0.5


def test_px4_circle_with_feed_forward_is_flown_slower_than_commanded() -> None:
    f = replay.fly("px4", "circle")
    speed = np.hypot(f.vel[:, 0], f.vel[:, 1])
    on = (f.t_s > 5.0) & (f.t_s < 30.0)
    assert 1.9 < float(np.median(speed[on])) < 2.6  # SITL: 2.16 of 3 m/s
    assert float(np.percentile(speed[on], 95)) < 2.9
    err = np.linalg.norm(f.vel[on] - f.sp_vel[on], axis=1)
    assert 0.5 < np.median(err) < 1.3  # SITL: median 0.99 m/s


@pytest.mark.parametrize(
    ("spec", "lo", "hi", "v_lo", "v_hi"),
    [(PX4_ESTIMATOR, 0.15, 0.4, 0.05, 0.2), (ARDU_ESTIMATOR, 0.03, 0.1, 0.005, 0.02)],
)
def test_estimator_error_has_the_measured_size_and_is_slow(
    spec: object, lo: float, hi: float, v_lo: float, v_hi: float
) -> None:
    est = Estimator(spec, 200, np.random.default_rng(3))  # type: ignore[arg-type]
    dt = 0.02
    samples = []
    for k in range(3000):  # 60 s
        est.advance(dt)
        if k % 50 == 0:
            samples.append(est.pos_err[:, 0].copy())
    pos = np.array(samples)
    assert lo < float(np.std(pos)) < hi
    assert v_lo < float(np.std(est.vel_err[:, 0])) < v_hi
    # Correlated over seconds: consecutive 1 s samples are alike.
    assert np.corrcoef(pos[:-1].ravel(), pos[1:].ravel())[0, 1] > 0.7


def _hover(autopilot: str, seconds: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    emu = replay._emulator(autopilot, "firmware", seed=5)
    replay.take_off(emu)
    ph = emu.phys
    true, rep, target = [], [], emu.links[0].vehicle._target.copy()
    end = emu.now_s + seconds
    while emu.now_s < end:
        emu.advance(emu.now_s + 0.2)
        true.append(ph.pos[0].copy())
        rep.append(emu.snapshot(geodetic=False).pos[0].copy())
    return np.array(true), np.array(rep), target


def test_px4_hold_wanders_in_the_estimate_and_in_truth() -> None:
    true, rep, target = _hover("px4", 60.0)
    off_rep = np.linalg.norm(rep[:, :2] - target[:2], axis=1)
    off_true = np.linalg.norm(true[:, :2] - target[:2], axis=1)
    # Reported: SITL's AUTO.LOITER hover has std 0.19/0.32 m (N/E), max 0.69 m horizontal.
    assert 0.08 < float(np.std(rep[:, 1])) < 0.45
    assert 0.2 < np.max(off_rep) < 1.2
    # The truth differs from the estimate by the position error (about +-0.5 m).
    assert 0.15 < np.max(np.linalg.norm(true[:, :2] - rep[:, :2], axis=1)) < 1.5
    assert np.max(off_true) > 0.15


def test_arducopter_hover_is_off_by_centimetres() -> None:
    true, rep, target = _hover("ardupilot", 30.0)
    off_true = np.linalg.norm(true[:, :2] - target[:2], axis=1)
    assert 0.01 < float(np.mean(off_true)) < 0.2
    # Reported: the recorded SITL GUIDED hover has std 3/5/1 mm (N/E/D), max 1.6 cm horizontal.
    sitl = json.loads((DATA / "arducopter" / "summary.json").read_text())["cases"]["hover"]
    std = np.std(rep, axis=0)
    assert np.all(std < 3.0 * np.array(sitl["std_ned_m"]) + 0.002)
    assert float(np.max(np.linalg.norm(rep[:, :2] - rep[:, :2].mean(0), axis=1))) < 0.05


def test_arducopter_guided_timeout_stops_and_holds_where_the_shaped_path_stops() -> None:
    emu = replay._emulator("ardupilot", "firmware", seed=1)
    replay.take_off(emu)
    veh = emu.links[0].vehicle
    for _ in range(25):  # 1 s of 3 m/s east
        replay._setpoint(emu, np.array([0.0, 3.0, 0.0]), np.zeros(3))
        emu.advance(emu.now_s + 0.04)
    t_last = emu.now_s
    emu.advance(t_last + 2.9)
    assert emu.phys.vel[0, 1] > 2.5  # GUID_TIMEOUT 3 s: still flying the last target
    emu.advance(t_last + 8.0)
    stop = veh.pos.copy()
    assert abs(emu.phys.vel[0, 1]) < 0.1
    assert veh.mode is Mode.GUIDED and veh.armed
    emu.advance(emu.now_s + 5.0)
    assert np.linalg.norm(veh.pos[:2] - stop[:2]) < 0.15  # holds, no drift back


def test_arducopter_loiter_without_rc_descends_at_pilot_speed_and_lands() -> None:
    emu = replay._emulator("ardupilot", "firmware", seed=2)
    replay.take_off(emu)
    link, veh = emu.links[0], emu.links[0].vehicle
    assert link._set_custom_mode(5, emu.now_s).name == "ACCEPTED"  # LOITER
    emu.advance(emu.now_s + 2.5)
    assert emu.phys.vel[0, 2] == pytest.approx(2.5, abs=0.15)  # PILOT_SPEED_DN 0 -> UP 2.5
    emu.advance(emu.now_s + 10.0)
    assert veh.on_ground
    emu.advance(emu.now_s + 11.0)  # DISARM_DELAY 10 s with the throttle low
    assert not veh.armed


def test_arducopter_loiter_follows_the_throttle_override() -> None:
    emu = replay._emulator("ardupilot", "firmware", seed=2)
    replay.take_off(emu)
    link, veh = emu.links[0], emu.links[0].vehicle
    link._set_custom_mode(5, emu.now_s)
    h0 = veh.height_m()
    end = emu.now_s + 5.0
    while emu.now_s < end:  # mid stick, refreshed well within RC_OVERRIDE_TIME
        veh.throttle(emu.now_s, 1500.0)
        emu.advance(emu.now_s + 0.5)
    assert abs(veh.height_m() - h0) < 0.3
    for _ in range(6):
        veh.throttle(emu.now_s, 2000.0)  # full up: PILOT_SPEED_UP
        emu.advance(emu.now_s + 0.5)
    assert emu.phys.vel[0, 2] == pytest.approx(-2.5, abs=0.2)


def test_brake_and_px4_hold_stop_at_the_stopping_point_and_hold() -> None:
    emu = replay._emulator("ardupilot", "firmware", seed=4)
    replay.take_off(emu)
    link, veh = emu.links[0], emu.links[0].vehicle
    for _ in range(100):
        replay._setpoint(emu, np.array([4.0, 0.0, 0.0]), np.zeros(3))
        emu.advance(emu.now_s + 0.04)
    x0 = veh.pos[0]
    link._set_custom_mode(17, emu.now_s)  # BRAKE
    emu.advance(emu.now_s + 8.0)
    x_stop = veh.pos[0]
    assert x_stop > x0 + 1.0  # it brakes forward, it does not fly back
    emu.advance(emu.now_s + 10.0)
    assert abs(veh.pos[0] - x_stop) < 0.2
    assert veh.height_m() > 9.0  # BRAKE holds the altitude (no throttle following)


def test_px4_hold_from_cruise_holds_at_its_projected_braking_point() -> None:
    """PX4's hold point leads the braking distance of its jerk-limited path (v (v / 2a +
    0.6 s) along the course, navigator Loiter), so it does not stop short and fly back."""
    emu = replay._emulator("px4", "firmware", seed=4)
    replay.take_off(emu)
    veh = emu.links[0].vehicle
    north = np.array([4.0, 0.0, 0.0])
    replay._setpoint(emu, north, np.zeros(3))
    emu.advance(emu.now_s + 0.05)
    replay._setpoint(emu, north, np.zeros(3))
    assert replay._command(emu, mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == 0  # OFFBOARD
    for _ in range(150):
        replay._setpoint(emu, north, np.zeros(3))
        emu.advance(emu.now_s + 0.04)
    x0, v = veh.pos[0], float(emu.phys.vel[0][0] + emu.phys.vel_err[0][0])
    z0 = veh.pos[2]
    assert replay._command(emu, mav.MAV_CMD_DO_SET_MODE, 1, 4, 3) == 0  # AUTO.LOITER
    emu.advance(emu.now_s + 15.0)
    projected = v * (v / (2.0 * veh.params["MPC_ACC_HOR"]) + 0.6)
    assert abs((veh.pos[0] - x0) - projected) < 0.4, (veh.pos[0] - x0, projected)
    assert abs(veh.pos[2] - z0) < 0.5, "at the altitude it had"


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_an_armed_vehicle_idles_on_the_ground_whatever_its_estimate_does(autopilot: str) -> None:
    # `iapf run --wind-m-s 10 --gust-m-s 4 --pos-drift-m 2` (PX4): armed in Hold, its estimate
    # sinking, the velocity loop lifted the vehicle 1.6 m before any take-off ("Takeoff
    # detected"), and the companion, judging the take-off by the state, never sent one
    emu = replay._emulator(autopilot, "firmware", seed=5)
    veh, ph = emu.links[0].vehicle, emu.phys
    emu.advance(1.5)
    if autopilot == "ardupilot":
        assert replay._command(emu, mav.MAV_CMD_DO_SET_MODE, 1, 4) == 0  # GUIDED
    assert replay._command(emu, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    end = emu.now_s + 8.0
    while emu.now_s < end:
        ph.vel_err[0] = (0.0, 0.0, 1.5)  # the estimate says: sinking at 1.5 m/s
        emu.advance(emu.now_s + 0.05)
        assert veh.on_ground and ph.pos[0, 2] == ph.ground_d[0], emu.now_s
    assert veh.armed and "takeoff_detected" not in veh.events
    ph.vel_err[0] = 0.0
    if autopilot == "ardupilot":
        assert replay._command(emu, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, 5.0) == 0
    else:
        alt = emu.links[0].home_alt_m() + 5.0
        nan = math.nan
        assert replay._command(emu, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, nan, nan, nan, alt) == 0
    replay._run_until(emu, lambda: veh.height_m() > 4.5, 30.0)  # a take-off still lifts it
