"""The real MAVSDK native binding flies the PX4 personality: discovery to landing, no disconnects."""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from typing import Any

import pytest
from mavsdk.asyncio import Autopilot, ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.mission_raw import MissionItem, MissionRawError, MissionRawResult
from mavsdk.plugins.offboard import OffboardError, VelocityNedYaw
from mavsdk.plugins.telemetry import FlightMode, LandedState

from tests.sim_bridge.conftest import run_emulator
from tests.support import wait_until

SPEEDUP = 3.0


class Latest:
    """Latest value of several MAVSDK subscriptions, filled by background tasks."""

    def __init__(self) -> None:
        self.values: dict[str, Any] = {}
        self.counts: dict[str, int] = {}
        self.connection: list[bool] = []

    async def follow(self, name: str, gen: AsyncIterator[Any]) -> None:
        async for value in gen:
            self.values[name] = value
            self.counts[name] = self.counts.get(name, 0) + 1

    async def follow_connection(self, gen: AsyncIterator[bool]) -> None:
        async for value in gen:
            self.connection.append(value)

    def get(self, name: str) -> Any:
        return self.values.get(name)

    def has(self, name: str, pred: Callable[[Any], bool]) -> bool:
        v = self.values.get(name)
        return v is not None and pred(v)


@asynccontextmanager
async def mavsdk_system(port: int) -> AsyncIterator[Any]:
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as mavsdk:
        await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await mavsdk.first_autopilot(timeout_s=10.0)
        assert system is not None, "MAVSDK did not discover the emulated autopilot"
        yield system


def _raw_waypoint() -> Any:
    """One NAV_WAYPOINT 10 m above home, in MAVLink's MISSION_ITEM_INT terms."""
    return MissionItem(0, 6, 16, 1, 1, 0.0, 0.0, 0.0, math.nan, 473977420, 85455940, 10.0, 0)


@pytest.mark.timeout(90)
async def test_mavsdk_full_flight() -> None:
    async with (
        run_emulator("--speedup", str(SPEEDUP)) as emu,
        mavsdk_system(emu.base_port) as system,
    ):
        assert await system.get_system_id() == 1
        assert await system.autopilot_type() == Autopilot.PX4
        tel, act = TelemetryAsync(system), ActionAsync(system)
        off, par = OffboardAsync(system), ParamAsync(system)
        await tel.set_rate_odometry(30.0)  # ODOMETRY is streamed on request only
        # Missions are not emulated, but honestly: MAVSDK (which needs the MISSION_INT capability
        # to try at all) downloads an empty mission and gets UNSUPPORTED for an upload.
        raw = MissionRawAsync(system)
        assert await raw.download_mission() == []
        with pytest.raises(MissionRawError) as err:
            await raw.upload_mission([_raw_waypoint()])
        assert err.value.result == MissionRawResult.UNSUPPORTED
        latest = Latest()
        async with asyncio.TaskGroup() as tg:
            tasks = [
                tg.create_task(latest.follow("pv", tel.subscribe_position_velocity_ned())),
                tg.create_task(latest.follow("pos", tel.subscribe_position())),
                tg.create_task(latest.follow("health", tel.subscribe_health())),
                tg.create_task(latest.follow("armed", tel.subscribe_armed())),
                tg.create_task(latest.follow("mode", tel.subscribe_flight_mode())),
                tg.create_task(latest.follow("landed", tel.subscribe_landed_state())),
                tg.create_task(latest.follow("in_air", tel.subscribe_in_air())),
                # telemetry.altitude() needs the ALTITUDE message (PX4 streams it at 10 Hz).
                tg.create_task(latest.follow("altitude", tel.subscribe_altitude())),
                tg.create_task(latest.follow("odometry", tel.subscribe_odometry())),
                tg.create_task(latest.follow_connection(system.is_connected_state())),
            ]
            try:
                await _fly(latest, act, off, par)
            finally:
                for t in tasks:
                    t.cancel()
        assert False not in latest.connection, "MAVSDK saw the vehicle disconnect"


async def _fly(latest: Latest, act: Any, off: Any, par: Any) -> None:
    # position_velocity_ned streams at >= 10 Hz of simulated time.
    await wait_until(lambda: latest.counts.get("pv", 0) >= 1, 10, "position_velocity_ned")
    n0, t0 = latest.counts["pv"], time.monotonic()
    await wait_until(lambda: latest.counts["pv"] >= n0 + 40, 10, "40 more pv updates")
    rate_sim_hz = (latest.counts["pv"] - n0) / (time.monotonic() - t0) / SPEEDUP
    assert rate_sim_hz >= 10.0, f"position_velocity_ned at {rate_sim_hz:.1f} Hz"

    # Position: vehicle 0 boots at the world origin (PX4 SITL's default home).
    await wait_until(lambda: latest.get("pos") is not None, 10, "position")
    pos = latest.get("pos")
    assert pos.latitude_deg == pytest.approx(47.397742, abs=2e-6)
    assert pos.longitude_deg == pytest.approx(8.545594, abs=2e-6)
    assert pos.absolute_altitude_m == pytest.approx(488.0, abs=0.05)
    assert abs(pos.relative_altitude_m) < 0.05

    await wait_until(
        lambda: latest.has(
            "health",
            lambda h: (
                h.is_armable
                and h.is_global_position_ok
                and h.is_local_position_ok
                and h.is_home_position_ok
            ),
        ),
        15,
        "health ok and armable",
    )

    await act.set_takeoff_altitude(4.0)
    assert await act.get_takeoff_altitude() == pytest.approx(4.0)
    assert await par.get_param_float("MIS_TAKEOFF_ALT") == pytest.approx(4.0)
    # An INT32 parameter round-trips through MAVSDK's PX4 (bytewise) encoding.
    await par.set_param_int("COM_RC_IN_MODE", 3)
    assert await par.get_param_int("COM_RC_IN_MODE") == 3
    await par.set_param_float("MPC_XY_VEL_MAX", 8.0)
    assert await par.get_param_float("MPC_XY_VEL_MAX") == pytest.approx(8.0)

    await act.arm()
    await wait_until(lambda: latest.get("armed") is True, 5, "armed")
    await act.takeoff()
    await wait_until(
        lambda: latest.has("pos", lambda p: p.relative_altitude_m > 3.8), 20, "takeoff altitude"
    )
    await wait_until(lambda: latest.get("in_air") is True, 5, "in air")
    # PX4 switches to Hold once the takeoff altitude is reached.
    await wait_until(lambda: latest.get("mode") == FlightMode.HOLD, 10, "hold after takeoff")
    assert latest.get("pos").relative_altitude_m < 4.3

    await act.hold()
    assert latest.get("mode") == FlightMode.HOLD

    # Offboard the way MAVSDK's own example does it: one setpoint (MAVSDK keeps streaming it),
    # then start at once. PX4 accepts because the last setpoint is recent.
    await off.set_velocity_ned(VelocityNedYaw(1.5, -0.5, 0.0, 0.0))
    await off.start()
    await wait_until(lambda: latest.get("mode") == FlightMode.OFFBOARD, 5, "offboard mode")
    assert await off.is_active()
    await wait_until(
        lambda: latest.has(
            "pv",
            lambda pv: (
                abs(pv.velocity.north_m_s - 1.5) < 0.05
                and abs(pv.velocity.east_m_s + 0.5) < 0.05
                and abs(pv.velocity.down_m_s) < 0.05
            ),
        ),
        10,
        "velocity setpoint tracked",
    )
    north0 = latest.get("pv").position.north_m
    await wait_until(
        lambda: latest.get("pv").position.north_m > north0 + 3.0, 10, "moving north at 1.5 m/s"
    )
    alt = latest.get("pos").relative_altitude_m
    assert alt == pytest.approx(4.0, abs=0.3)
    altitude = latest.get("altitude")
    assert altitude is not None, "MAVSDK telemetry.altitude() never updated"
    assert altitude.altitude_relative_m == pytest.approx(alt, abs=0.3)
    assert altitude.altitude_amsl_m == pytest.approx(488.0 + alt, abs=0.3)
    # ODOMETRY (PX4: local NED pose, body-frame velocity) agrees with position_velocity_ned.
    odo, pv = latest.get("odometry"), latest.get("pv")
    assert odo is not None, "MAVSDK telemetry.odometry() never updated"
    assert odo.position_body.x_m == pytest.approx(pv.position.north_m, abs=0.3)
    assert odo.position_body.z_m == pytest.approx(pv.position.down_m, abs=0.3)
    vb = odo.velocity_body
    assert math.hypot(vb.x_m_s, vb.y_m_s, vb.z_m_s) == pytest.approx(math.hypot(1.5, 0.5), abs=0.1)

    await off.stop()
    await wait_until(lambda: latest.get("mode") == FlightMode.HOLD, 5, "hold after offboard stop")
    await wait_until(
        lambda: latest.has(
            "pv", lambda pv: math.hypot(pv.velocity.north_m_s, pv.velocity.east_m_s) < 0.1
        ),
        10,
        "stopped after offboard stop",
    )

    await act.land()
    await wait_until(lambda: latest.get("mode") == FlightMode.LAND, 5, "land mode")
    await wait_until(
        lambda: latest.get("landed") == LandedState.ON_GROUND and latest.get("armed") is False,
        40,
        "landed and disarmed",
    )
    assert latest.get("in_air") is False
    assert abs(latest.get("pos").relative_altitude_m) < 0.1


async def _start_offboard(off: Any) -> None:
    """Start offboard, retrying while PX4 still refuses because the stream is too young."""
    deadline = time.monotonic() + 5.0
    while True:
        try:
            await off.start()
            return
        except OffboardError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.1)


@pytest.mark.timeout(90)
async def test_mavsdk_flies_the_arducopter_personality_once_it_asks_for_streams() -> None:
    """ArduCopter streams on request: MAVSDK's set_rate_* (SET_MESSAGE_INTERVAL) turns them on."""
    async with (
        run_emulator("--autopilot", "ardupilot", "--speedup", "4") as emu,
        mavsdk_system(emu.base_port) as system,
    ):
        assert await system.autopilot_type() == Autopilot.ARDUPILOT
        tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
        for name in (
            "position",
            "home",
            "in_air",
            "landed_state",
            "velocity_ned",
            "position_velocity_ned",
            "gps_info",
            "raw_gps",
            "battery",
            "health",  # SYS_STATUS: MAVSDK's is_armable
            "attitude_euler",
        ):
            await getattr(tel, f"set_rate_{name}")(10.0)
        latest = Latest()
        async with asyncio.TaskGroup() as tg:
            tasks = [
                tg.create_task(latest.follow("pv", tel.subscribe_position_velocity_ned())),
                tg.create_task(latest.follow("pos", tel.subscribe_position())),
                tg.create_task(latest.follow("health", tel.subscribe_health())),
                tg.create_task(latest.follow("armed", tel.subscribe_armed())),
                tg.create_task(latest.follow("mode", tel.subscribe_flight_mode())),
                tg.create_task(latest.follow_connection(system.is_connected_state())),
            ]
            try:
                await wait_until(
                    lambda: latest.has("health", lambda h: h.is_armable), 15, "armable"
                )
                await act.set_takeoff_altitude(5.0)
                # ArduPilot parameters are C-cast encoded; MAVSDK knows that from the autopilot.
                par = ParamAsync(system)
                await par.set_param_int("DISARM_DELAY", 8)
                assert await par.get_param_int("DISARM_DELAY") == 8
                await par.set_param_float("GUID_TIMEOUT", 2.5)
                assert await par.get_param_float("GUID_TIMEOUT") == pytest.approx(2.5)
                # RTL_ALT is an AP_Int32 in cm: MAVSDK reads and writes it as an int (after
                # RTL_ALT_M of ArduCopter >= 4.7 goes unanswered, as on a real 4.5).
                assert await act.get_return_to_launch_altitude() == pytest.approx(15.0)
                await act.set_return_to_launch_altitude(12.0)
                assert await par.get_param_int("RTL_ALT") == 1200
                await act.arm()
                await act.takeoff()  # MAVSDK switches to GUIDED and sends the altitude in param7
                await wait_until(
                    lambda: latest.has("pos", lambda p: p.relative_altitude_m > 4.7), 20, "takeoff"
                )
                await off.set_velocity_ned(VelocityNedYaw(0.0, 1.0, 0.0, 0.0))
                await _start_offboard(off)  # GUIDED for ArduPilot
                await wait_until(
                    lambda: latest.has("pv", lambda pv: abs(pv.velocity.east_m_s - 1.0) < 0.05),
                    10,
                    "velocity tracked in GUIDED",
                )
                await off.stop()
                await act.land()
                await wait_until(lambda: latest.get("armed") is False, 40, "landed and disarmed")
            finally:
                for t in tasks:
                    t.cancel()
        assert False not in latest.connection
