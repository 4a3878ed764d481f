"""pymavlink against the ArduCopter personality: streams on request, GUIDED flight, timeouts."""

from __future__ import annotations

import math

from tests.sim_bridge.mavclient import (
    NAN,
    answer_step,
    ardu_mode,
    armed,
    command,
    connect,
    custom_mode,
    emulator,
    leave_lockstep,
    mavutil,
    recv,
    setpoint_local,
    wait_armable,
    wait_mode,
)

M = mavutil.mavlink
ACCEPTED, FAILED, UNSUPPORTED = 0, 4, 3
STABILIZE, GUIDED, LOITER, RTL, LAND, BRAKE = 0, 4, 5, 6, 9, 17


def _count(conn: object, kind: str, between: str, n_between: int = 2) -> int:
    """How many ``kind`` messages arrive while ``n_between`` ``between`` messages pass."""
    seen, marks = 0, 0
    while marks < n_between:
        msg = recv(conn, [kind, between], 5)
        if msg.get_type() == between:
            marks += 1
        elif marks >= 1:
            seen += 1
    return seen


def _rate_hz(conn: object, kind: str, span_s: float = 2.0) -> float:
    """Rate of ``kind`` in simulated time, from the messages' own time_boot_ms."""
    first = recv(conn, kind, 3)
    n, last = 0, first
    while (last.time_boot_ms - first.time_boot_ms) / 1000.0 < span_s:
        last = recv(conn, kind, 3)
        n += 1
    return n / ((last.time_boot_ms - first.time_boot_ms) / 1000.0)


def test_streams_only_on_request() -> None:
    with emulator("--autopilot", "ardupilot", "--speedup", "10", "--boot-s", "1") as emu:
        c = connect(emu)
        hb = recv(c, "HEARTBEAT", 3)
        assert (hb.autopilot, hb.type, hb.custom_mode) == (
            M.MAV_AUTOPILOT_ARDUPILOTMEGA,
            M.MAV_TYPE_QUADROTOR,
            STABILIZE,
        )
        # Nothing but heartbeats until asked.
        assert _count(c, "LOCAL_POSITION_NED", "HEARTBEAT", 3) == 0
        assert _count(c, "ATTITUDE", "HEARTBEAT", 2) == 0
        # REQUEST_DATA_STREAM (POSITION group at 10 Hz): GLOBAL_POSITION_INT + LOCAL_POSITION_NED.
        c.mav.request_data_stream_send(1, 1, M.MAV_DATA_STREAM_POSITION, 10, 1)
        recv(c, "LOCAL_POSITION_NED", 3)
        rate = _rate_hz(c, "GLOBAL_POSITION_INT")
        assert 9.0 <= rate <= 10.5, rate
        # SET_MESSAGE_INTERVAL for one message.
        ack = command(c, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 50_000)
        assert ack.result == ACCEPTED
        rate = _rate_hz(c, "ATTITUDE")
        assert 18.0 <= rate <= 20.5, rate
        # Stop the group again.
        c.mav.request_data_stream_send(1, 1, M.MAV_DATA_STREAM_POSITION, 0, 0)
        recv(c, "HEARTBEAT", 3)
        assert _count(c, "GLOBAL_POSITION_INT", "HEARTBEAT", 2) == 0
        # One-shot REQUEST_MESSAGE works too (HOME_POSITION, GPS_GLOBAL_ORIGIN, AUTOPILOT_VERSION).
        wait_armable_via_request(c)
        for msg_id, kind in (
            (M.MAVLINK_MSG_ID_HOME_POSITION, "HOME_POSITION"),
            (M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, "GPS_GLOBAL_ORIGIN"),
            (M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, "AUTOPILOT_VERSION"),
        ):
            assert command(c, M.MAV_CMD_REQUEST_MESSAGE, msg_id).result == ACCEPTED
            recv(c, kind, 3)
        # The deprecated GET_HOME_POSITION (410) that older GCSs send is still answered.
        assert command(c, M.MAV_CMD_GET_HOME_POSITION).result == ACCEPTED
        home = recv(c, "HOME_POSITION", 3)
        assert abs(home.latitude / 1e7 - 47.397742) < 1e-5
        # Integer parameters keep ArduCopter's integer types (RTL_ALT is an AP_Int32 in cm).
        c.mav.param_request_read_send(1, 1, b"RTL_ALT", -1)
        pv = recv(c, "PARAM_VALUE", 3, lambda m: m.param_id == "RTL_ALT")
        assert (pv.param_type, pv.param_value) == (M.MAV_PARAM_TYPE_INT32, 1500.0)
        c.mav.param_request_read_send(1, 1, b"LAND_SPEED", -1)
        pv = recv(c, "PARAM_VALUE", 3, lambda m: m.param_id == "LAND_SPEED")
        assert (pv.param_type, pv.param_value) == (M.MAV_PARAM_TYPE_INT16, 50.0)


def wait_armable_via_request(c: object) -> None:
    assert (
        command(c, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_SYS_STATUS, 200_000).result == 0
    )
    wait_armable(c)


def test_guided_takeoff_vel_acc_and_guided_timeout() -> None:
    with emulator("--autopilot", "ardupilot", "--speedup", "5", "--boot-s", "1") as emu:
        c = connect(emu, sysid=250, compid=191)
        c.mav.request_data_stream_send(1, 1, M.MAV_DATA_STREAM_ALL, 20, 1)
        command(c, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 33_333)
        command(c, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HEARTBEAT, 100_000)
        wait_armable(c)
        # Takeoff outside GUIDED or disarmed fails, as on ArduCopter.
        assert command(c, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, 5).result == FAILED
        ack = command(c, M.MAV_CMD_DO_SET_MODE, 1, GUIDED)
        assert (ack.result, ack.target_system, ack.target_component) == (ACCEPTED, 250, 191)
        wait_mode(c, GUIDED, 3)
        assert command(c, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, 5).result == FAILED
        assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ACCEPTED
        assert command(c, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, 5).result == ACCEPTED
        recv(c, "GLOBAL_POSITION_INT", 20, lambda m: m.relative_alt > 4850)
        lp = recv(c, "LOCAL_POSITION_NED", 5, lambda m: abs(m.vz) < 0.05)
        assert custom_mode(c) == GUIDED

        # vel + acc feed-forward, type_mask 3079 in LOCAL_NED: accelerate north at 1 m/s^2 to 3 m/s.
        t0 = lp.time_boot_ms / 1000.0
        errors = []
        while True:
            lp = recv(c, "LOCAL_POSITION_NED", 2)
            t = lp.time_boot_ms / 1000.0 - t0
            v_ref = min(t, 3.0)
            a_ref = 1.0 if t < 3.0 else 0.0
            if t > 0.5:
                errors.append(math.dist((lp.vx, lp.vy, lp.vz), (v_ref, 0.0, 0.0)))
            setpoint_local(c, lp.time_boot_ms, (v_ref, 0.0, 0.0), (a_ref, 0.0, 0.0))
            answer_step(c, lp.time_boot_ms)  # lockstep: never outrun on a busy machine
            if t > 6.0:
                break
        leave_lockstep(c)
        assert max(errors) < 0.25
        assert abs(lp.vx - 3.0) < 0.05
        # Stop sending: after GUID_TIMEOUT (3 s) the vehicle stops but stays in GUIDED.
        t_last = lp.time_boot_ms
        moving = recv(c, "LOCAL_POSITION_NED", 2, lambda m: m.time_boot_ms > t_last + 2500)
        assert moving.vx > 2.9  # still flying the last target before the timeout
        stopped = recv(c, "LOCAL_POSITION_NED", 10, lambda m: abs(m.vx) < 0.05)
        assert stopped.time_boot_ms - t_last > 3000
        assert custom_mode(c) == GUIDED
        hb = recv(c, "HEARTBEAT", 2)
        assert armed(hb)

        # ArduPilot ignores whole groups: velocity with only vz "ignored" still uses vz.
        setpoint_local(c, 0, (0.0, 0.0, 0.8), (0.0, 0.0, 0.0), type_mask=0b0000_1101_1110_0111)
        lp = recv(c, "LOCAL_POSITION_NED", 5, lambda m: m.vz > 0.7)
        setpoint_local(c, 0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))

        # SET_MODE message: acked with the message id (11), as ArduPilot does.
        c.mav.set_mode_send(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, BRAKE)
        ack = recv(c, "COMMAND_ACK", 3, lambda m: m.command == 11)
        assert ack.result == ACCEPTED
        wait_mode(c, BRAKE, 3)
        # Setpoints outside GUIDED are ignored.
        setpoint_local(c, 0, (2.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        lp = recv(c, "LOCAL_POSITION_NED", 3)
        assert abs(lp.vx) < 0.3
        assert ardu_mode(c, 99) == FAILED
        assert ardu_mode(c, LAND) == ACCEPTED
        wait_mode(c, LAND, 3)
        recv(c, "EXTENDED_SYS_STATE", 60, lambda m: m.landed_state == M.MAV_LANDED_STATE_ON_GROUND)
        recv(c, "HEARTBEAT", 10, lambda m: not armed(m))
        assert custom_mode(c) == LAND


def test_rtl_returns_home_and_lands() -> None:
    with emulator("--autopilot", "ardupilot", "--speedup", "10", "--boot-s", "1") as emu:
        c = connect(emu)
        c.mav.request_data_stream_send(1, 1, M.MAV_DATA_STREAM_ALL, 10, 1)
        wait_armable(c)
        home = recv(c, "LOCAL_POSITION_NED", 3)
        assert ardu_mode(c, GUIDED) == ACCEPTED
        assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ACCEPTED
        assert command(c, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, 10).result == ACCEPTED
        recv(c, "GLOBAL_POSITION_INT", 20, lambda m: m.relative_alt > 9800)
        # Targets are taken once the takeoff is complete (landed state IN_AIR, not TAKEOFF).
        recv(c, "EXTENDED_SYS_STATE", 10, lambda m: m.landed_state == M.MAV_LANDED_STATE_IN_AIR)
        # Fly 20 m east with a position target (type_mask: position only).
        setpoint_local(
            c, 0, (0, 0, 0), (0, 0, 0), type_mask=3576, pos=(home.x, home.y + 20.0, home.z - 10.0)
        )
        recv(c, "LOCAL_POSITION_NED", 30, lambda m: abs(m.y - home.y - 20.0) < 0.3)
        assert ardu_mode(c, RTL) == ACCEPTED
        recv(c, "GLOBAL_POSITION_INT", 30, lambda m: m.relative_alt > 14800)  # RTL_ALT 15 m
        recv(c, "EXTENDED_SYS_STATE", 120, lambda m: m.landed_state == M.MAV_LANDED_STATE_ON_GROUND)
        end = recv(c, "LOCAL_POSITION_NED", 3)
        assert math.hypot(end.x - home.x, end.y - home.y) < 0.5
        recv(c, "HEARTBEAT", 10, lambda m: not armed(m))
