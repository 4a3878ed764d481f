"""A failure inside a resource's own loop (the link's transport, the bus's loop) reaches its
owner as a named error (LinkLost, BusFailed) from the resource's next call; the owner's task is
never cancelled by it (it would be logged "interrupted" and exit 130)."""

from __future__ import annotations

import asyncio

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.errors import BusFailed, LinkLost
from companion.mavlink.codec import MavCodec
from companion.mavlink.link import MavlinkLink
from companion.mavlink.url import parse_link_url
from companion.swarm.bus import SwarmBus, parse_broker_url
from companion.swarm.codec import StateMsg
from companion.swarm.topics import Topics
from tests.support import free_tcp_port, wait_until

pytestmark = pytest.mark.timeout(60)


async def test_a_tcp_autopilot_that_hangs_up_is_link_lost_not_a_cancel() -> None:
    """An autopilot on TCP (as ArduCopter SITL or mavlink-router serve) sends its HEARTBEAT
    and a position, then closes the connection."""
    port = free_tcp_port()
    codec = MavCodec(1, 1)
    close = asyncio.Event()

    async def autopilot(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        hb = codec.mav.heartbeat_encode(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, mavlink.MAV_STATE_STANDBY
        )
        pos = codec.mav.local_position_ned_encode(1000, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        writer.write(codec.encode(hb) + codec.encode(pos))
        await writer.drain()
        await close.wait()
        writer.close()
        await writer.wait_closed()

    server = await asyncio.start_server(autopilot, "127.0.0.1", port)
    try:
        async with MavlinkLink(parse_link_url(f"tcpout://127.0.0.1:{port}"), name="t") as link:
            kin = await link.next_kinematics(timeout_s=10.0)
            assert kin.time_boot_s == 1.0
            close.set()
            with pytest.raises(LinkLost, match="the server closed the connection"):
                await link.next_kinematics(timeout_s=10.0)
            with pytest.raises(LinkLost):  # every later call says so too
                await link.arm()
        current = asyncio.current_task()
        assert current is not None and current.cancelling() == 0, "the owner was not cancelled"
    finally:
        server.close()
        await server.wait_closed()


async def test_a_failure_in_the_bus_loop_is_bus_failed_not_a_cancel(amqtt_broker: str) -> None:
    """The bus's loop fails (here the owner's own ``on_stamp`` callback raises on a state):
    the bus says BusFailed from its next call, its owner goes on to handle it."""
    topics = Topics("failtest")
    broker = parse_broker_url(amqtt_broker)

    def broken(vid: str, t_s: float) -> None:
        raise ZeroDivisionError("a bug in the owner's callback")

    async with (
        SwarmBus(broker, topics, "F1", ["L"], on_stamp=broken) as victim,
        SwarmBus(broker, topics, "L", ["F1"]) as lead,
    ):
        assert await victim.wait_connected(10.0) and await lead.wait_connected(10.0)
        t = 100.0

        def failed() -> bool:
            nonlocal t
            t += 0.1
            lead.publish_state(
                StateMsg("L", 1, t, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), "go", True, False, None)
            )
            return victim.failure is not None

        await wait_until(failed, 10.0, "the bus loop failed")
        with pytest.raises(BusFailed, match="ZeroDivisionError"):
            victim.check()
        with pytest.raises(BusFailed):
            await victim.wait_states(lambda: False, 1.0)
        assert not victim.connected
        assert lead.connected, "the other bus is untouched"
    current = asyncio.current_task()
    assert current is not None and current.cancelling() == 0, "the owner was not cancelled"
