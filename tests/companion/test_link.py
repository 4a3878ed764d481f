"""The pymavlink link against the real emulator: refusals carry their result code, no hangs."""

from __future__ import annotations

import asyncio
import sys
from collections.abc import AsyncIterator
from pathlib import Path

import pytest

from companion.errors import CommandRejected
from companion.fly.merge import read_events
from companion.mavlink.link import MavlinkLink
from companion.mavlink.url import parse_link_url
from tests.companion.conftest import Mosquitto
from tests.support import free_udp_port_range, wait_until


@pytest.fixture(params=["px4", "ardupilot"])
async def emulator(request: pytest.FixtureRequest) -> AsyncIterator[tuple[str, int]]:
    base = free_udp_port_range(1)
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "sim_bridge", "--vehicles", "1", "--base-port", str(base),
        "--autopilot", request.param, "--speedup", "5", "--boot-s", "30",
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.DEVNULL,
    )  # fmt: skip
    assert proc.stdout is not None
    async with asyncio.timeout(30):
        while (await proc.stdout.readline()).strip() != b"READY":
            pass
    try:
        yield request.param, base
    finally:
        proc.terminate()
        await proc.wait()


async def test_refused_arm_and_mode_raise_with_the_result_code(emulator: tuple[str, int]) -> None:
    autopilot, port = emulator
    async with MavlinkLink(parse_link_url(f"udpin://127.0.0.1:{port}"), name="t") as link:
        await link.wait_connected(20.0)
        assert link.flavour.name == autopilot
        # still booting (no GPS fix yet, --boot-s 30): arming must be refused, not hang
        async with asyncio.timeout(10):
            with pytest.raises(CommandRejected) as arm:
                await link.arm()
        assert arm.value.command == "MAV_CMD_COMPONENT_ARM_DISARM"
        assert arm.value.result in (1, 2, 4)  # TEMPORARILY_REJECTED, DENIED, FAILED
        assert arm.value.result_name in str(arm.value)
        if autopilot == "px4":
            # OFFBOARD without a setpoint stream is refused by PX4
            async with asyncio.timeout(10):
                with pytest.raises(CommandRejected) as mode:
                    await link.enter_offboard()
            assert mode.value.command == "MAV_CMD_DO_SET_MODE"
            assert mode.value.result != 0
        assert link.counters()["rx"] > 10


async def test_no_arm_waits_for_a_pilot_then_flies(tmp_path: Path, mosquitto: Mosquitto) -> None:
    """--no-arm: the companion waits; a pilot on the GCS port arms and takes off; the
    companion then takes over in OFFBOARD and flies a one-vehicle mission to the end."""
    mission = tmp_path / "solo.yaml"
    mission.write_text(SOLO)
    base = free_udp_port_range(1)
    gcs = free_udp_port_range(1)
    emu = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "sim_bridge", "--mission", str(mission), "--base-port", str(base),
        "--gcs-port", str(gcs), "--speedup", "5",
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.DEVNULL,
    )  # fmt: skip
    assert emu.stdout is not None
    comp = None
    try:
        async with asyncio.timeout(30):
            while (await emu.stdout.readline()).strip() != b"READY":
                pass
        logs = tmp_path / "L"
        comp = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "companion", "companion", "--mission", str(mission),
            "--vehicle", "L", "--connect", f"udpin://127.0.0.1:{base}",
            "--broker", mosquitto.url, "--no-arm", "--log", str(logs),
            stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.DEVNULL,
        )  # fmt: skip
        await wait_until(lambda: "operator" in phases(logs), 30.0, "companion waits for a pilot")
        pilot_url = parse_link_url(f"udpin://127.0.0.1:{gcs}")
        async with MavlinkLink(pilot_url, name="pilot", component_id=190) as pilot:
            await pilot.wait_connected(20.0)
            await wait_until(
                lambda: (s := pilot.status()) is not None and s.gps_ok and s.home_set,
                30.0, "vehicle ready",
            )  # fmt: skip
            assert not pilot.status().armed  # type: ignore[union-attr]
            await pilot.takeoff(10.0)  # the pilot: MIS_TAKEOFF_ALT, arm, takeoff
            async with asyncio.timeout(60):
                rc = await comp.wait()
        assert rc == 0
        assert phases(logs)[-3:] == ["arrived", "hold", "done"]
    finally:
        for p in (comp, emu):
            if p is not None and p.returncode is None:
                p.terminate()
                await p.wait()


def phases(folder: Path) -> list[str]:
    return [str(e["phase"]) for e in read_events(folder) if e["event"] == "phase"]


SOLO = """
schema_version: 1
name: solo
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
vehicles:
  - {id: L, start_m: [0.0, 0.0, 10.0]}
leader: L
target_m: [25.0, 0.0, 10.0]
on_arrival: hold
limits: {geofence: {min_m: [-20.0, -20.0, 2.0], max_m: [60.0, 20.0, 30.0]}}
"""
