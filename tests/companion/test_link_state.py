"""Commands judged by the vehicle's state, against the real emulator withholding COMMAND_ACKs
(``--drop-ack``): an arm whose ACK is lost but which HEARTBEAT shows armed, a take-off whose
ACK is lost but which is climbing, a mode change HEARTBEAT's custom_mode confirms, all
succeed; a command the state never confirms still fails, naming what was awaited."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator

import pytest

from companion.errors import WaitTimeout
from companion.mavlink.link import MavlinkLink
from companion.mavlink.url import parse_link_url
from tests.support import one_emulator, wait_until

pytestmark = pytest.mark.timeout(120)
WITHHELD = "MAV_CMD_NAV_TAKEOFF,MAV_CMD_COMPONENT_ARM_DISARM,MAV_CMD_DO_SET_MODE"


@pytest.fixture(params=["px4", "ardupilot"])
async def no_acks(request: pytest.FixtureRequest) -> AsyncIterator[tuple[str, int]]:
    async with one_emulator(
        "--autopilot", request.param, "--speedup", "5",
        "--fidelity", "ideal", "--drop-ack", WITHHELD,
    ) as base:  # fmt: skip
        yield request.param, base


async def ready_link(port: int) -> MavlinkLink:
    link = MavlinkLink(parse_link_url(f"udpin://127.0.0.1:{port}"), name="t")
    await link.__aenter__()
    await link.wait_connected(20.0)

    def armable() -> bool:
        st = link.status()
        return st is not None and st.gps_ok and st.home_set and st.prearm_ok

    await wait_until(armable, 30.0, "vehicle armable")
    return link


async def test_takeoff_arm_and_mode_without_any_ack_succeed_on_the_state(
    no_acks: tuple[str, int],
) -> None:
    autopilot, port = no_acks
    link = await ready_link(port)
    try:
        async with asyncio.timeout(60):
            await link.takeoff(5.0)
        assert link.taking_off(), "returned once the vehicle was climbing"
        st = link.status()
        assert st is not None and st.armed
        judged = link.counters()["judged_by_state"]
        # arm and take-off (and ArduCopter's GUIDED first): every one without its ACK
        assert judged == (3 if autopilot == "ardupilot" else 2)
        async with asyncio.timeout(30):
            await link.hold()
        st = link.status()
        assert st is not None and st.mode == link.flavour.hold.name
        assert link.counters()["judged_by_state"] == judged + 1
    finally:
        await link.__aexit__(None, None, None)


async def test_a_command_the_state_never_confirms_still_times_out(
    no_acks: tuple[str, int],
) -> None:
    _, port = no_acks
    link = await ready_link(port)
    try:
        # a take-off of a vehicle that is not armed: no ACK, and it never climbs
        async with asyncio.timeout(30):
            with pytest.raises(WaitTimeout, match="COMMAND_ACK for MAV_CMD_NAV_TAKEOFF"):
                await link.command(22, 0, 0, 0, 0, 0, 0, 5.0, done=link.taking_off)
        st = link.status()
        assert st is not None and not st.armed
    finally:
        await link.__aexit__(None, None, None)
