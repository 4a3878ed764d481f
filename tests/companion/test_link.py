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
from tests.support import free_udp_port_range, one_emulator, wait_until


@pytest.fixture(params=["px4", "ardupilot"])
async def emulator(request: pytest.FixtureRequest) -> AsyncIterator[tuple[str, int]]:
    async with one_emulator(
        "--autopilot", request.param, "--speedup", "5",
        "--lockstep", "--boot-s", "60", "--ekf-origin-s", "2",
    ) as base:  # fmt: skip
        yield request.param, base


async def test_refused_arm_and_mode_raise_with_the_result_code(emulator: tuple[str, int]) -> None:
    autopilot, port = emulator
    async with MavlinkLink(parse_link_url(f"udpin://127.0.0.1:{port}"), name="t") as link:
        await link.wait_connected(20.0)
        assert link.flavour.name == autopilot
        # connected once the EKF origin is set (2 s), still booting (not armable before 60 s):
        # arming must be refused, not hang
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
        "--gcs-port", str(gcs), "--speedup", "5", "--lockstep",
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
            sys.executable, "-m", "companion", "companion", "--lockstep", "--mission", str(mission),
            "--vehicle", "L", "--connect", f"udpin://127.0.0.1:{base}",
            "--broker", mosquitto.url, "--no-arm", "--log", str(logs), "--insecure",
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


async def test_a_vehicle_booted_1_km_from_its_start_is_not_armed(
    tmp_path: Path, mosquitto: Mosquitto
) -> None:
    """The emulator boots the vehicle where SOLO puts it; the companion is given the same
    mission with its origin 1 km further north: it refuses, says why, and nothing arms."""
    booted = tmp_path / "booted.yaml"
    booted.write_text(SOLO)
    far = tmp_path / "far.yaml"
    far.write_text(SOLO.replace("lat_deg: 47.397742", "lat_deg: 47.388749"))  # 1.0 km south
    base = free_udp_port_range(1)
    gcs = free_udp_port_range(1)
    emu = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "sim_bridge", "--mission", str(booted), "--base-port", str(base),
        "--gcs-port", str(gcs), "--speedup", "5", "--lockstep",
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.DEVNULL,
    )  # fmt: skip
    assert emu.stdout is not None
    try:
        async with asyncio.timeout(30):
            while (await emu.stdout.readline()).strip() != b"READY":
                pass
        logs = tmp_path / "L"
        async with MavlinkLink(parse_link_url(f"udpin://127.0.0.1:{gcs}"), name="gcs") as gcs_link:
            await gcs_link.wait_connected(20.0)
            comp = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "companion", "companion", "--lockstep", "--mission", str(far),
                "--vehicle", "L", "--connect", f"udpin://127.0.0.1:{base}",
                "--broker", mosquitto.url, "--log", str(logs), "--insecure",
                stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.PIPE,
            )  # fmt: skip
            async with asyncio.timeout(60):
                _, err = await comp.communicate()
            assert comp.returncode == 1
            ends = [e for e in read_events(logs) if e["event"] == "end"]
            outcome = ends[-1]["outcome"] if ends else ""
            assert outcome.startswith("refused to start: "), ends
            assert 990.0 < float(outcome.split()[3]) < 1010.0, outcome
            assert "tolerances.start_m" in ends[-1]["outcome"]
            actions = [
                e for e in read_events(logs) if e["event"] in ("action_done", "action_failed")
            ]
            assert actions == [], "nothing was commanded"
            status = gcs_link.status()
            assert status is not None and not status.armed
    finally:
        if emu.returncode is None:
            emu.terminate()
            await emu.wait()
