"""pymavlink against the PX4 personality: acks, arming, takeoff, offboard vel+acc, failsafes, params."""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import pytest

from tests.sim_bridge.mavclient import (
    NAN,
    answer_step,
    armed,
    command,
    connect,
    custom_mode,
    emulator,
    leave_lockstep,
    mavutil,
    px4_mode,
    recv,
    recv_timed,
    setpoint_local,
    wait_armable,
    wait_mode,
)

M = mavutil.mavlink
ACCEPTED, DENIED, TEMP_REJECTED, UNSUPPORTED = 0, 2, 1, 3
LOITER = (4 << 16) | (3 << 24)
TAKEOFF = (4 << 16) | (2 << 24)
LAND = (4 << 16) | (6 << 24)
RTL = (4 << 16) | (5 << 24)
OFFBOARD = 6 << 16


def test_heartbeat_acks_and_arming_rules() -> None:
    with emulator("--speedup", "10", "--boot-s", "15") as emu:
        c = connect(emu, sysid=42, compid=77)
        hb = recv(c, "HEARTBEAT", 3)
        assert (hb.type, hb.autopilot) == (M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4)
        assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
        assert hb.custom_mode == LOITER
        # Still booting (no GPS fix yet): arming is refused, honestly, and addressed to us.
        ack = command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert (ack.result, ack.target_system, ack.target_component) == (TEMP_REJECTED, 42, 77)
        # A command for another system is not ours: no ack; the next one for us is acked.
        c.mav.command_long_send(7, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, 148, *[NAN] * 6)
        ack = command(c, M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
        assert ack.result == ACCEPTED
        interval = recv(c, "MESSAGE_INTERVAL", 2)
        assert 0 < interval.interval_us <= 1e6 / 30
        # An unknown command is UNSUPPORTED, with the same command id.
        assert command(c, 31999).result == UNSUPPORTED
        # AUTOPILOT_VERSION on request, with the capabilities MAVSDK looks for.
        assert command(c, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION).result == 0
        av = recv(c, "AUTOPILOT_VERSION", 2)
        for cap in (
            M.MAV_PROTOCOL_CAPABILITY_MAVLINK2,
            M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
            M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT,
            M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED,
            M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,
            M.MAV_PROTOCOL_CAPABILITY_MISSION_INT,
        ):
            assert av.capabilities & cap
        wait_armable(c)
        # The deprecated GET_HOME_POSITION (410) is answered with HOME_POSITION, and ALTITUDE
        # (MAVSDK's telemetry.altitude) streams by default, as on PX4's onboard link.
        assert command(c, M.MAV_CMD_GET_HOME_POSITION).result == ACCEPTED
        recv(c, "HOME_POSITION", 2)
        alt = recv(c, "ALTITUDE", 2)
        assert abs(alt.altitude_amsl - 488.0) < 0.05 and abs(alt.altitude_relative) < 0.05
        ack = command(c, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ODOMETRY, 100_000)
        assert ack.result == ACCEPTED
        odo = recv(c, "ODOMETRY", 2)
        assert (odo.frame_id, odo.child_frame_id) == (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_FRD)
        lp = recv(c, "LOCAL_POSITION_NED", 2)
        assert abs(odo.x - lp.x) < 0.05 and abs(odo.y - lp.y) < 0.05 and abs(odo.z - lp.z) < 0.05
        # Heartbeats at 20 Hz to time the auto-disarm (SET_MESSAGE_INTERVAL is honoured).
        ack = command(c, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HEARTBEAT, 50_000)
        assert ack.result == ACCEPTED
        ack = command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert ack.result == ACCEPTED
        _, t0 = recv_timed(c, "HEARTBEAT", 2, armed)
        # Armed on the ground without taking off: PX4 disarms after COM_DISARM_PRFLT (10 s).
        _, t1 = recv_timed(c, "HEARTBEAT", 5, lambda m: not armed(m))
        assert 9.85 <= t1 - t0 <= 10.15
        # Disarm in flight is refused unless forced: take off, then try.
        assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ACCEPTED
        assert command(c, M.MAV_CMD_NAV_TAKEOFF).result == ACCEPTED
        recv(c, "GLOBAL_POSITION_INT", 10, lambda m: m.relative_alt > 1000)
        assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == DENIED


def test_takeoff_offboard_vel_acc_tracking_and_loss_failsafe(tmp_path: Path) -> None:
    stats = tmp_path / "stats.json"
    with emulator("--speedup", "5", "--boot-s", "1", "--stats-out", str(stats)) as emu:
        c = connect(emu)
        wait_armable(c)
        # MIS_TAKEOFF_ALT via the parameter protocol: PARAM_VALUE echoes name, type and value.
        c.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 6.0, M.MAV_PARAM_TYPE_REAL32)
        pv = recv(c, "PARAM_VALUE", 3, lambda m: m.param_id == "MIS_TAKEOFF_ALT")
        assert (pv.param_value, pv.param_type) == (6.0, M.MAV_PARAM_TYPE_REAL32)
        assert pv.param_count > 6 and 0 <= pv.param_index < pv.param_count
        c.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", 1.0, M.MAV_PARAM_TYPE_REAL32)
        recv(c, "PARAM_VALUE", 3, lambda m: m.param_id == "COM_OF_LOSS_T")

        assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ACCEPTED
        assert command(c, M.MAV_CMD_NAV_TAKEOFF).result == ACCEPTED  # all-NaN: MIS_TAKEOFF_ALT
        assert custom_mode(c) == TAKEOFF
        recv(c, "GLOBAL_POSITION_INT", 20, lambda m: m.relative_alt > 5850)
        wait_mode(c, LOITER, 5)  # PX4 holds after the takeoff
        # Heartbeats at 10 Hz to time mode switches below (SET_MESSAGE_INTERVAL is honoured).
        ack = command(c, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HEARTBEAT, 100_000)
        assert ack.result == ACCEPTED

        # No setpoint stream yet: OFFBOARD is refused.
        assert px4_mode(c, 6) == TEMP_REJECTED
        # Stream vel + acc feed-forward (type_mask 3079, LOCAL_NED) on the vehicle's clock:
        # a circle of radius 5 m at 2 m/s, v = w x r, a = -w^2 r.
        omega, speed = 0.4, 2.0

        def ref(t: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
            th = omega * t
            vel = (-speed * math.sin(th), speed * math.cos(th), 0.0)
            acc = (-speed * omega * math.cos(th), -speed * omega * math.sin(th), 0.0)
            return vel, acc

        # The client answers every step (lockstep), as a companion does: the emulator never
        # runs ahead of it, so the tracking verdict is the same on a busy machine.
        lp = recv(c, "LOCAL_POSITION_NED", 2)
        t_start = lp.time_boot_ms / 1000.0
        accepted_at = None
        errors: list[float] = []
        while True:
            lp = recv(c, "LOCAL_POSITION_NED", 2)
            t = lp.time_boot_ms / 1000.0 - t_start
            if t < 0.9:  # keep position until the stream is established
                setpoint_local(c, lp.time_boot_ms, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
                answer_step(c, lp.time_boot_ms)
                continue
            if accepted_at is None:
                setpoint_local(c, lp.time_boot_ms, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
                answer_step(c, lp.time_boot_ms)
                result = px4_mode(c, 6)
                assert result in (ACCEPTED, TEMP_REJECTED)
                if result == ACCEPTED:
                    accepted_at = t
                continue
            tau = t - accepted_at
            vel, acc = ref(tau)
            if tau > 1.5:  # after the initial transient the reference is tracked closely
                errors.append(math.dist((lp.vx, lp.vy, lp.vz), ref(tau - 0.0)[0]))
            setpoint_local(c, lp.time_boot_ms, vel, acc)
            answer_step(c, lp.time_boot_ms)
            if tau > 8.0:
                break
        # Stop streaming: after COM_OF_LOSS_T the vehicle leaves OFFBOARD and holds. Leave the
        # lockstep first, before reading anything else: a member that reads a HEARTBEAT instead
        # of answering the next step holds simulated time (and so the heartbeat) until the
        # emulator's wall-clock bound drops it, counted as a timeout (one CI run with two CPU
        # hogs: timeouts_total 1, leaves 0).
        leave_lockstep(c)
        t_last = lp.time_boot_ms
        assert accepted_at is not None and accepted_at < 2.5
        assert custom_mode(c) == OFFBOARD
        assert max(errors) < 0.25, f"velocity tracking error up to {max(errors):.2f} m/s"
        assert sum(errors) / len(errors) < 0.12
        hb, t_mode = recv_timed(c, "HEARTBEAT", 5, lambda m: m.custom_mode != OFFBOARD)
        assert hb.custom_mode == LOITER and armed(hb)
        assert 0.95 <= t_mode - t_last / 1000.0 <= 2.0  # (upper bound: this client may lag)
        st = recv(c, "LOCAL_POSITION_NED", 10, lambda m: math.hypot(m.vx, m.vy) < 0.05)
        assert abs(st.z - lp.z) < 0.3  # holds its altitude
    # the tracking ran in lockstep: every step answered, none waited out, and the goodbye heard
    ls = json.loads(stats.read_text())["lockstep"]
    assert ls["answers"] > 200 and ls["timeouts_total"] == 0 and ls["leaves"] == 1, ls


def test_modes_params_land_and_rtl() -> None:
    with emulator("--speedup", "10", "--boot-s", "1") as emu:
        c = connect(emu)
        wait_armable(c)
        c.mav.param_request_list_send(1, 1)
        first = recv(c, "PARAM_VALUE", 3)
        names = {first.param_id}
        while len(names) < first.param_count:
            names.add(recv(c, "PARAM_VALUE", 3).param_id)
        for name in (
            "MIS_TAKEOFF_ALT",
            "COM_OF_LOSS_T",
            "MPC_XY_VEL_MAX",
            "MPC_Z_VEL_MAX_UP",
            "MPC_Z_VEL_MAX_DN",
            "MPC_ACC_HOR",
        ):
            assert name in names
        # INT32 parameters travel bytewise (PX4): the int's bytes in the float field.
        raw = struct.unpack("<f", struct.pack("<i", 4))[0]
        c.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", raw, M.MAV_PARAM_TYPE_INT32)
        pv = recv(c, "PARAM_VALUE", 3, lambda m: m.param_id == "COM_OBL_RC_ACT")
        assert pv.param_type == M.MAV_PARAM_TYPE_INT32
        assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 4
        c.mav.param_request_read_send(1, 1, b"COM_OBL_RC_ACT", -1)
        pv = recv(c, "PARAM_VALUE", 3, lambda m: m.param_id == "COM_OBL_RC_ACT")
        assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 4

        # Unknown / unavailable modes are refused; the mode does not change.
        assert px4_mode(c, 4, 4) == DENIED  # AUTO.MISSION without a mission
        assert px4_mode(c, 1) == DENIED  # MANUAL without RC
        assert custom_mode(c) == LOITER
        assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ACCEPTED
        # PX4 takeoff altitude in param7 is AMSL.
        home = recv(c, "HOME_POSITION", 5)
        # Below home + MIS_TAKEOFF_ALT (e.g. a relative altitude by mistake) is raised to it.
        assert command(c, M.MAV_CMD_NAV_TAKEOFF, *[NAN] * 6, 8.0).result == ACCEPTED
        recv(c, "GLOBAL_POSITION_INT", 20, lambda m: m.relative_alt > 2400)
        wait_mode(c, LOITER, 5)
        g = recv(c, "GLOBAL_POSITION_INT", 5)
        assert g.relative_alt < 2700
        amsl = home.altitude / 1000.0 + 8.0
        assert command(c, M.MAV_CMD_NAV_TAKEOFF, *[NAN] * 6, amsl).result == ACCEPTED
        recv(c, "GLOBAL_POSITION_INT", 20, lambda m: m.relative_alt > 7850)
        wait_mode(c, LOITER, 5)
        # Move away with a reposition in local offset via SET_MODE message then RTL.
        c.mav.set_mode_send(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, LAND)
        ack = recv(c, "COMMAND_ACK", 3, lambda m: m.command == M.MAV_CMD_DO_SET_MODE)
        assert ack.result == ACCEPTED
        wait_mode(c, LAND, 3)
        recv(c, "EXTENDED_SYS_STATE", 5, lambda m: m.landed_state == M.MAV_LANDED_STATE_LANDING)
        recv(c, "GLOBAL_POSITION_INT", 30, lambda m: m.relative_alt < 4000)
        assert px4_mode(c, 4, 5) == ACCEPTED  # RTL: climbs to RTL_RETURN_ALT, returns, lands
        wait_mode(c, RTL, 3)
        recv(c, "GLOBAL_POSITION_INT", 60, lambda m: m.relative_alt > 29000)
        recv(c, "EXTENDED_SYS_STATE", 120, lambda m: m.landed_state == M.MAV_LANDED_STATE_ON_GROUND)
        recv(c, "HEARTBEAT", 10, lambda m: not armed(m))
        end = recv(c, "LOCAL_POSITION_NED", 2)
        assert math.hypot(end.x - home.x, end.y - home.y) < 0.5
        assert end.z == pytest.approx(home.z, abs=0.05)
