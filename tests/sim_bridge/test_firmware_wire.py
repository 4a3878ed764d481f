"""``--fidelity firmware`` over real sockets with pymavlink: boot, STATUSTEXT, streams, clocks, TCP,
takeoff speed, LOITER and failsafes as the real autopilots do them."""

from __future__ import annotations

import math
from typing import Any

import pytest

from tests.sim_bridge.mavclient import (
    NAN,
    ardu_mode,
    armed,
    command,
    connect,
    emulator,
    mavutil,
    px4_mode,
    recv,
    recv_timed,
    setpoint_local,
    wait_armable,
    wait_mode,
)
from tests.support import free_tcp_port

M = mavutil.mavlink
ACCEPTED, FAILED = 0, 4
GUIDED, LOITER = 4, 5
FW = ("--fidelity", "firmware")


def _texts_until(conn: Any, needle: str, timeout: float) -> list[str]:
    """STATUSTEXTs received up to and including the first one containing ``needle``."""
    seen: list[str] = []
    while True:
        msg = recv(conn, "STATUSTEXT", timeout)
        seen.append(str(msg.text))
        if needle in msg.text:
            return seen


def test_arducopter_boot_sequence_origin_then_armable() -> None:
    # Boot scaled down: armable at 8 s, EKF origin at 0.45 x 8 = 3.6 s (real: 18 of 40 s).
    with emulator("--autopilot", "ardupilot", *FW, "--boot-s", "8", "--speedup", "4") as emu:
        c = connect(emu)
        c.mav.request_data_stream_send(1, 1, M.MAV_DATA_STREAM_ALL, 10, 1)
        gp, t_gp = recv_timed(c, "GLOBAL_POSITION_INT", 5)
        if t_gp < 3.4:
            # Before the origin: GLOBAL_POSITION_INT without a position, no LOCAL_POSITION_NED.
            assert (gp.lat, gp.lon, gp.relative_alt) == (0, 0, 0)
            assert command(c, M.MAV_CMD_DO_SET_MODE, 1, GUIDED).result == FAILED
        texts = _texts_until(c, "origin set", 10)
        assert "EKF3 IMU0 origin set" in texts
        lp, t_lp = recv_timed(c, "LOCAL_POSITION_NED", 3)
        assert t_lp >= 3.6 - 0.05
        gp = recv(c, "GLOBAL_POSITION_INT", 3)
        assert abs(gp.lat / 1e7 - 47.397742) < 1e-4
        # Position modes are possible once the origin is set, arming only after the boot.
        assert ardu_mode(c, GUIDED) == ACCEPTED
        _, t_now = recv_timed(c, "LOCAL_POSITION_NED", 3)
        if t_now < 7.5:
            assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == FAILED
        wait_armable(c, 15)
        assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ACCEPTED
        assert "Arming motors" in _texts_until(c, "Arming motors", 3)


def test_px4_origin_only_on_request_and_ready_for_takeoff() -> None:
    with emulator("--autopilot", "px4", *FW, "--boot-s", "2", "--speedup", "5") as emu:
        c = connect(emu)
        assert "[commander] Ready for takeoff!" in _texts_until(c, "Ready for takeoff", 10)
        # Streamed by default like PX4: local position; but never GPS_GLOBAL_ORIGIN by itself.
        ack = command(
            c, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, 200_000
        )
        assert ack.result == ACCEPTED
        seen = 0
        first = recv(c, "LOCAL_POSITION_NED", 3)
        while True:
            msg = recv(c, ["LOCAL_POSITION_NED", "GPS_GLOBAL_ORIGIN"], 3)
            if msg.get_type() == "GPS_GLOBAL_ORIGIN":
                seen += 1
            elif msg.time_boot_ms - first.time_boot_ms > 3000:
                break
        assert seen == 0
        ack = command(c, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
        assert ack.result == ACCEPTED
        origin = recv(c, "GPS_GLOBAL_ORIGIN", 3)
        assert abs(origin.latitude / 1e7 - 47.397742) < 1e-3


def _climb_rate_m_s(c: Any, seconds: float) -> tuple[float, list[str]]:
    """Fastest climb rate (LOCAL_POSITION_NED vz) in ``seconds`` of vehicle time; STATUSTEXTs."""
    first = None
    fastest, texts = 0.0, []
    while True:
        msg = recv(c, ["LOCAL_POSITION_NED", "STATUSTEXT"], 3)
        if msg.get_type() == "STATUSTEXT":
            texts.append(str(msg.text))
            continue
        first = first or msg
        fastest = max(fastest, -msg.vz)
        if msg.time_boot_ms - first.time_boot_ms > seconds * 1000:
            return fastest, texts


@pytest.mark.parametrize("tko_speed", [None, 1.0])
def test_px4_takeoff_climbs_at_mpc_tko_speed(tko_speed: float | None) -> None:
    with emulator("--autopilot", "px4", *FW, "--boot-s", "1", "--speedup", "5") as emu:
        c = connect(emu)
        wait_armable(c)
        if tko_speed is not None:
            c.mav.param_set_send(1, 1, b"MPC_TKO_SPEED", tko_speed, M.MAV_PARAM_TYPE_REAL32)
            recv(c, "PARAM_VALUE", 3, lambda m: m.param_id == "MPC_TKO_SPEED")
        home = recv(c, "HOME_POSITION", 5)
        alt = home.altitude / 1000.0 + 10.0
        assert command(c, M.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, alt).result == ACCEPTED
        assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ACCEPTED
        rate, texts = _climb_rate_m_s(c, 5.0)
        want = 1.5 if tko_speed is None else tko_speed
        assert want - 0.2 < rate < want + 0.25
        assert "Takeoff detected" in texts


def test_arducopter_guided_takeoff_climbs_at_wpnav_speed_up() -> None:
    with emulator("--autopilot", "ardupilot", *FW, "--boot-s", "1", "--speedup", "5") as emu:
        c = connect(emu)
        c.mav.request_data_stream_send(1, 1, M.MAV_DATA_STREAM_ALL, 10, 1)
        command(c, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 33_333)
        wait_armable(c)
        assert ardu_mode(c, GUIDED) == ACCEPTED
        assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ACCEPTED
        # ArduCopter says so on arming (waited for here: the next command's wait would drop it)
        recv(c, "STATUSTEXT", 5, lambda m: m.text == "Arming motors")
        assert command(c, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, 15).result == ACCEPTED
        rate, _ = _climb_rate_m_s(c, 7.0)
        assert 2.3 < rate < 2.75  # WPNAV_SPEED_UP 250 cm/s, shaped with WPNAV_ACCEL_Z 1 m/s^2


def test_arducopter_loiter_without_rc_descends_and_lands_guided_position_holds() -> None:
    with emulator("--autopilot", "ardupilot", *FW, "--boot-s", "1", "--speedup", "8") as emu:
        c = connect(emu)
        c.mav.request_data_stream_send(1, 1, M.MAV_DATA_STREAM_ALL, 10, 1)
        wait_armable(c)
        home = recv(c, "LOCAL_POSITION_NED", 3)
        assert ardu_mode(c, GUIDED) == ACCEPTED
        assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ACCEPTED
        assert command(c, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, 12).result == ACCEPTED
        recv(c, "GLOBAL_POSITION_INT", 30, lambda m: m.relative_alt > 11700)
        recv(c, "EXTENDED_SYS_STATE", 10, lambda m: m.landed_state == M.MAV_LANDED_STATE_IN_AIR)
        # GUIDED position target (type_mask 3576) 6 m north: flown to and held.
        target = (home.x + 6.0, home.y, home.z - 12.0)
        setpoint_local(c, 0, (0, 0, 0), (0, 0, 0), type_mask=3576, pos=target)
        lp = recv(c, "LOCAL_POSITION_NED", 30, lambda m: abs(m.x - target[0]) < 0.3)
        first = lp
        while lp.time_boot_ms - first.time_boot_ms < 5000:
            lp = recv(c, "LOCAL_POSITION_NED", 3)
            assert math.dist((lp.x, lp.y, lp.z), target) < 0.6
        # LOITER with no RC (throttle 1000): down at ~2.5 m/s, lands, disarms.
        assert ardu_mode(c, LOITER) == ACCEPTED
        lp = recv(c, "LOCAL_POSITION_NED", 10, lambda m: m.vz > 2.3)
        assert lp.vz < 2.7
        recv(c, "EXTENDED_SYS_STATE", 30, lambda m: m.landed_state == M.MAV_LANDED_STATE_ON_GROUND)
        assert "Disarming motors" in _texts_until(c, "Disarming motors", 15)  # DISARM_DELAY
        assert not armed(recv(c, "HEARTBEAT", 3))


def test_px4_offboard_loss_holds_then_returns() -> None:
    with emulator("--autopilot", "px4", *FW, "--boot-s", "1", "--speedup", "8") as emu:
        c = connect(emu)
        wait_armable(c)
        home = recv(c, "HOME_POSITION", 5)
        alt = home.altitude / 1000.0 + 5.0
        assert command(c, M.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, alt).result == ACCEPTED
        assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ACCEPTED
        wait_mode(c, (4 << 16) | (3 << 24), 30)  # AUTO.LOITER after the takeoff
        for _ in range(5):
            setpoint_local(c, 0, (0.0, 1.0, 0.0), (0.0, 0.0, 0.0))
            recv(c, "LOCAL_POSITION_NED", 2)
        assert px4_mode(c, 6) == ACCEPTED
        wait_mode(c, 6 << 16, 3)
        # Stop streaming: after COM_OF_LOSS_T (1 s) Hold for COM_FAIL_ACT_T (5 s), then Return.
        texts = _texts_until(c, "entering Hold", 10)
        assert any("Failsafe activated" in t for t in texts)
        wait_mode(c, (4 << 16) | (3 << 24), 3)
        _, t_hold = recv_timed(c, "LOCAL_POSITION_NED", 3)
        recv(c, "HEARTBEAT", 15, lambda m: m.custom_mode == (4 << 16) | (5 << 24))
        _, t_rtl = recv_timed(c, "LOCAL_POSITION_NED", 3)
        assert 4.0 < t_rtl - t_hold < 6.5


def test_clock_offsets_and_whole_second_launch_time() -> None:
    args = ("--autopilot", "ardupilot", *FW, "--boot-s", "1", "--clock-offsets-s", "0,1.5")
    with emulator(*args, "--speedup", "2", vehicles=2) as emu:
        clocks = []
        for i in range(2):
            c = connect(emu, i)
            c.mav.request_data_stream_send(i + 1, 1, M.MAV_DATA_STREAM_EXTRA3, 4, 1)
            st = recv(c, "SYSTEM_TIME", 5, lambda m, i=i: m.get_srcSystem() == i + 1)
            clocks.append(st.time_unix_usec - st.time_boot_ms * 1000)
        # The launch time is a whole second (up to time_boot_ms's rounding); vehicle 1 is 1.5 s on.
        assert clocks[0] % 1_000_000 < 1000 or clocks[0] % 1_000_000 > 999_000
        assert abs((clocks[1] - clocks[0]) / 1e6 - 1.5) < 0.002


def test_arducopter_tcp_server_like_sitl() -> None:
    base = free_tcp_port()
    args = ("--autopilot", "ardupilot", *FW, "--boot-s", "1", "--tcp", str(base))
    with emulator(*args, "--speedup", "4") as emu:
        assert any(f"tcp 127.0.0.1:{base}" in line for line in emu.lines)
        c = mavutil.mavlink_connection(
            f"tcp:127.0.0.1:{base}", source_system=255, source_component=190
        )
        emu.conns.append(c)
        assert c.wait_heartbeat(timeout=10) is not None
        c.mav.request_data_stream_send(1, 1, M.MAV_DATA_STREAM_EXTENDED_STATUS, 5, 1)
        wait_armable(c, 10)
        assert ardu_mode(c, GUIDED) == ACCEPTED
        assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ACCEPTED
