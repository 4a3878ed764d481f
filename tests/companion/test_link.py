"""The pymavlink link against the real emulator: refusals carry their result code, no hangs."""

from __future__ import annotations

import asyncio
import sys
from collections.abc import AsyncIterator

import pytest

from companion.errors import CommandRejected
from companion.mavlink.link import MavlinkLink
from companion.mavlink.url import parse_link_url
from tests.support import free_udp_port_range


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
