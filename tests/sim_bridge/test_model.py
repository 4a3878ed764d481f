"""Pure model tests: point-mass physics, the autopilot state machine, params, schedules, faults."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_bridge.faults import FaultConfig, Faults
from sim_bridge.geo import Geodetic, layout, ned_to_geodetic
from sim_bridge.params import PX4_PARAMS, Encoding, ParamStore, decode_value, encode_value
from sim_bridge.physics import Physics
from sim_bridge.telemetry import PX4_DEFAULT_RATES_HZ, STREAM_COLUMN, Schedule
from sim_bridge.vehicle import Flavour, Mode, Result, Setpoint, Timing, Vehicle

DT = 1.0 / 250.0


def _airborne(n: int = 1, alt: float = 10.0) -> Physics:
    ph = Physics(n)
    for i in range(n):
        ph.place(i, np.array([0.0, 0.0, 0.0]))
        ph.pos[i, 2] = -alt
    ph.armed[:] = True
    return ph


def _run(ph: Physics, seconds: float) -> None:
    for _ in range(round(seconds / DT)):
        ph.step(DT)


def test_velocity_plus_acceleration_feed_forward_tracks_a_reference_exactly() -> None:
    ph = _airborne()
    w, r = 0.5, 4.0
    worst = 0.0
    for k in range(round(10.0 / DT)):
        t = k * DT
        v_ref = np.array([-r * w * math.sin(w * t), r * w * math.cos(w * t), 0.0])
        a_ref = np.array([-r * w * w * math.cos(w * t), -r * w * w * math.sin(w * t), 0.0])
        if k == 0:
            ph.vel[0] = v_ref
        ph.vel_sp[0] = v_ref
        ph.acc_sp[0] = a_ref
        ph.step(DT)
        worst = max(worst, float(np.linalg.norm(ph.vel[0] - (v_ref + a_ref * DT))))
    assert worst < 0.01


def test_without_feed_forward_the_lag_shows() -> None:
    ph = _airborne()
    ph.tau_s[:] = 0.5
    ph.vel_sp[0] = (0.0, 2.0, 0.0)
    _run(ph, 0.5)  # one time constant: ~63 %
    assert ph.vel[0, 1] == pytest.approx(2.0 * (1 - math.exp(-1)), abs=0.05)


def test_limits_keep_direction_and_vertical_limits_are_asymmetric() -> None:
    ph = _airborne()
    ph.v_xy_max[:] = 5.0
    ph.vel_sp[0] = (30.0, 40.0, -10.0)  # 50 m/s horizontal, 10 m/s up
    _run(ph, 5.0)
    v = ph.vel[0]
    assert math.hypot(v[0], v[1]) == pytest.approx(5.0, abs=0.01)
    assert v[1] / v[0] == pytest.approx(40.0 / 30.0, rel=1e-6)
    assert v[2] == pytest.approx(-3.0, abs=0.01)  # MPC_Z_VEL_MAX_UP default
    ph.vel_sp[0] = (0.0, 0.0, 10.0)
    _run(ph, 3.0)
    assert ph.vel[0, 2] == pytest.approx(1.5, abs=0.01)  # MPC_Z_VEL_MAX_DN default


def test_acceleration_limit() -> None:
    ph = _airborne()
    ph.tau_s[:] = 0.05
    ph.vel_sp[0] = (10.0, 0.0, 0.0)
    ph.step(DT)
    assert np.linalg.norm(ph.acc[0, :2]) == pytest.approx(3.0, abs=1e-9)


def test_position_setpoint_converges_without_overshoot_and_ground_stops_a_fall() -> None:
    ph = _airborne(alt=5.0)
    ph.pos_sp[0] = (3.0, -2.0, -5.0)
    _run(ph, 15.0)
    assert ph.pos[0] == pytest.approx([3.0, -2.0, -5.0], abs=0.01)
    ph.armed[:] = False
    ph.pos_sp[0] = np.nan
    _run(ph, 3.0)
    assert ph.pos[0, 2] == pytest.approx(0.0)
    assert ph.on_ground[0] and not ph.vel[0].any()


def test_steps_are_deterministic_and_vectorised() -> None:
    a, b = _airborne(3), _airborne(3)
    for ph in (a, b):
        ph.vel_sp[:] = [(1.0, 0.0, 0.0), (0.0, 2.0, -1.0), (np.nan, np.nan, np.nan)]
        ph.acc_sp[2] = (0.5, 0.0, 0.0)
    _run(a, 2.0)
    _run(b, 1.0)
    _run(b, 1.0)
    assert np.array_equal(a.pos, b.pos)
    assert a.vel[2, 0] == pytest.approx(1.0, abs=1e-9)  # acceleration-only axis


def _vehicle(flavour: Flavour = Flavour.PX4, warmup_s: float = 1.0) -> Vehicle:
    from sim_bridge.params import ARDUCOPTER_PARAMS

    ph = Physics(1)
    ph.place(0, np.array([1.0, 2.0, 0.5]))
    specs = PX4_PARAMS if flavour is Flavour.PX4 else ARDUCOPTER_PARAMS
    enc = Encoding.BYTEWISE if flavour is Flavour.PX4 else Encoding.CAST
    return Vehicle(
        0, flavour, ParamStore(specs, enc), ph, Timing(boot_s=2.0, offboard_warmup_s=warmup_s)
    )


def _fly(v: Vehicle, t0: float, seconds: float, on_tick: object = None) -> float:
    t = t0
    for k in range(round(seconds / DT)):
        if k % 5 == 0:
            if callable(on_tick):
                on_tick(t)
            v.update(t)
        v.phys.step(DT)
        t += DT
    return t


def test_px4_arming_takeoff_offboard_warmup_and_loss() -> None:
    v = _vehicle()
    assert v.arm(0.5) is Result.TEMPORARILY_REJECTED  # booting
    assert v.arm(2.0) is Result.ACCEPTED
    assert v.takeoff(2.0, v.params["MIS_TAKEOFF_ALT"]) is Result.ACCEPTED
    t = _fly(v, 2.0, 6.0)
    assert v.mode is Mode.HOLD and v.height_m() == pytest.approx(2.5, abs=0.15)
    assert v.set_mode(t, Mode.OFFBOARD) is Result.TEMPORARILY_REJECTED  # no stream
    sp = Setpoint(np.full(3, np.nan), np.array([1.0, 0.0, 0.0]), np.zeros(3))
    v.external_setpoint(t, sp)
    t = _fly(v, t, 0.5, lambda now: v.external_setpoint(now, sp))
    assert v.set_mode(t, Mode.OFFBOARD) is Result.TEMPORARILY_REJECTED  # stream too young
    t = _fly(v, t, 0.6, lambda now: v.external_setpoint(now, sp))
    assert v.set_mode(t, Mode.OFFBOARD) is Result.ACCEPTED
    t = _fly(v, t, 3.0, lambda now: v.external_setpoint(now, sp))
    assert v.phys.vel[0, 0] == pytest.approx(1.0, abs=0.01)
    last = t
    t = _fly(v, t, 0.9)
    assert v.mode is Mode.OFFBOARD
    t = _fly(v, t, 0.3)
    assert v.mode is Mode.HOLD and v.failsafe
    assert t - last > v.params["COM_OF_LOSS_T"]
    assert v.disarm(t) is Result.DENIED  # flying
    v.land(t)
    t = _fly(v, t, 12.0)
    assert not v.armed and v.on_ground  # disarmed COM_DISARM_LAND after touchdown


def test_px4_default_offboard_needs_only_a_recent_setpoint() -> None:
    """PX4's commander accepts OFFBOARD once the last setpoint is recent (MAVSDK's usual flow)."""
    v = _vehicle(warmup_s=Timing().offboard_warmup_s)
    assert v.arm(2.0) is Result.ACCEPTED
    assert v.takeoff(2.0, v.params["MIS_TAKEOFF_ALT"]) is Result.ACCEPTED
    t = _fly(v, 2.0, 6.0)
    assert v.set_mode(t, Mode.OFFBOARD) is Result.TEMPORARILY_REJECTED  # no stream at all
    sp = Setpoint(np.full(3, np.nan), np.array([1.0, 0.0, 0.0]), np.zeros(3))
    v.external_setpoint(t, sp)
    assert v.set_mode(t + 0.01, Mode.OFFBOARD) is Result.ACCEPTED
    t = _fly(v, t, 2.0)  # the stream stops: offboard loss after COM_OF_LOSS_T
    assert v.mode is Mode.HOLD
    assert v.set_mode(t, Mode.OFFBOARD) is Result.TEMPORARILY_REJECTED  # stale stream


def test_ardupilot_guided_timeout_stops_but_stays_guided() -> None:
    v = _vehicle(Flavour.ARDUCOPTER)
    assert v.takeoff(3.0, 5.0) is Result.FAILED  # not GUIDED
    assert v.set_mode(3.0, Mode.GUIDED) is Result.ACCEPTED
    assert v.arm(3.0) is Result.ACCEPTED
    assert v.takeoff(3.0, 5.0) is Result.ACCEPTED
    t = _fly(v, 3.0, 8.0)
    assert v.height_m() == pytest.approx(5.0, abs=0.15)
    sp = Setpoint(np.full(3, np.nan), np.array([0.0, 2.0, 0.0]), np.zeros(3))
    assert v.external_setpoint(t, sp)
    t = _fly(v, t, 2.9)
    assert v.phys.vel[0, 1] == pytest.approx(2.0, abs=0.01)
    t = _fly(v, t, 2.0)
    assert v.mode is Mode.GUIDED and v.guided_stopped
    assert abs(v.phys.vel[0, 1]) < 0.05


def test_auto_disarm_on_the_ground_after_ten_seconds() -> None:
    v = _vehicle()
    v.arm(2.0)
    t = _fly(v, 2.0, 9.9)
    assert v.armed
    _fly(v, t, 0.2)
    assert not v.armed


def test_param_encodings() -> None:
    assert encode_value(3.5, 9, Encoding.BYTEWISE) == 3.5
    raw = encode_value(7, 6, Encoding.BYTEWISE)
    assert raw != 7.0 and decode_value(raw, 6, Encoding.BYTEWISE) == 7
    assert encode_value(7, 6, Encoding.CAST) == 7.0 and decode_value(7.0, 6, Encoding.CAST) == 7
    store = ParamStore(PX4_PARAMS, Encoding.BYTEWISE)
    assert store.set("MPC_XY_VEL_MAX", 100.0) and store["MPC_XY_VEL_MAX"] == 20.0  # clamped
    assert not store.set("MPC_XY_VEL_MAX", math.nan)


def test_schedule_keeps_rates_by_deadline() -> None:
    s = Schedule(2, PX4_DEFAULT_RATES_HZ)
    col = STREAM_COLUMN[32]  # LOCAL_POSITION_NED at 30 Hz
    count = 0
    t = 0.0
    while t < 10.0:
        rows, cols = s.due(t)
        count += int(np.sum((cols == col) & (rows == 0)))
        t += 0.007  # ticks that do not divide the period
    assert count == pytest.approx(300, abs=1)


def test_layout_gives_every_vehicle_its_own_origin_and_faults_are_seeded() -> None:
    world = Geodetic(47.0, 8.0, 500.0)
    starts = np.array([[0.0, 0.0, 20.0], [10.0, 0.0, 20.0]])
    a = layout(world, starts, np.random.default_rng(1))
    b = layout(world, starts, np.random.default_rng(1))
    assert np.array_equal(a.origin_lat_deg, b.origin_lat_deg)
    lat, lon, alt = ned_to_geodetic(a, a.start_ned)
    import pymap3d

    for i in range(2):
        e, n, u = pymap3d.geodetic2enu(lat[i], lon[i], alt[i], 47.0, 8.0, 500.0)
        assert (e, n, u) == pytest.approx((starts[i, 0], starts[i, 1], 0.0), abs=1e-6)
        assert np.linalg.norm(a.start_ned[i]) > 1.0  # the boot point is not the EKF origin
    f1 = Faults(FaultConfig(loss=0.5, gust_m_s=1.0), 2, np.random.default_rng(3))
    f2 = Faults(FaultConfig(loss=0.5, gust_m_s=1.0), 2, np.random.default_rng(3))
    assert [f1.drop_out() for _ in range(50)] == [f2.drop_out() for _ in range(50)]
    f1.advance(1.0)
    f2.advance(1.0)
    assert np.array_equal(f1.wind(), f2.wind())


def test_the_emulator_core_is_identical_however_time_is_batched() -> None:
    """What --speedup changes is only how much simulated time one tick covers."""
    from sim_bridge.config import from_args, parser
    from sim_bridge.server import Emulator

    def flight(tick_s: float) -> np.ndarray:
        cfg = from_args(
            parser().parse_args(["--vehicles", "2", "--boot-s", "1", "--fidelity", "ideal"])
        )
        emu = Emulator(cfg)
        veh = [link.vehicle for link in emu.links]
        sp = Setpoint(np.full(3, np.nan), np.array([1.0, -0.5, 0.0]), np.zeros(3))
        t = 0.0
        while t < 20.0 - 1e-9:
            t = round(t + tick_s, 9)
            emu.advance(t)
            emu.emit_telemetry()
            now = emu.now_s
            if abs(now - 2.0) < 1e-9:
                for v in veh:
                    assert v.arm(now) is Result.ACCEPTED
                    assert v.takeoff(now, 3.0) is Result.ACCEPTED
            if 8.0 <= now < 12.0 and abs(now / 0.04 - round(now / 0.04)) < 1e-6:
                veh[1].external_setpoint(now, sp)  # 25 Hz, whatever the tick
            if abs(now - 9.2) < 1e-9:
                assert veh[1].set_mode(now, Mode.OFFBOARD) is Result.ACCEPTED
        return emu.phys.pos.copy()

    slow, fast = flight(0.004), flight(0.04)  # 1 step per tick vs 10 per tick
    assert np.array_equal(slow, fast)
    assert np.linalg.norm(slow[1, :2] - slow[0, :2]) > 3.0


def test_the_wind_pushes_a_flying_vehicle_but_never_lifts_a_grounded_one() -> None:
    # PX4 SIH's fitted self-drag (1.0/s) is not what the wind pushes with: 10 m/s of wind
    # is a typical airframe's 3 m/s^2, within PX4's tilt limit; and a gust with an upward
    # component does not lift an armed vehicle standing on the ground
    ph = Physics(2)
    ph.place(0, np.array([0.0, 0.0, 0.0]))
    ph.place(1, np.array([5.0, 0.0, 0.0]))
    ph.pos[1, 2] = -10.0
    ph.armed[:] = True
    ph.drag_per_s = 1.0
    ph.wind[:] = [10.0, 0.0, -1.0]
    ph.step_thrust(np.zeros((2, 3)), DT)  # the first step finds vehicle 1 in the air
    ph.step_thrust(np.zeros((2, 3)), DT)
    assert ph.on_ground[0] and np.array_equal(ph.pos[0], [0.0, 0.0, 0.0])
    assert ph.acc[1] == pytest.approx([3.0, 0.0, -0.3])
