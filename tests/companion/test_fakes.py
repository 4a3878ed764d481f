"""The shipped fakes themselves (companion.testing): the virtual clock jumps and catches a
deadlock, the in-memory broker keeps retained values and publishes a killed client's will to
the real SwarmBus, the fake vehicle flies its modes."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from companion.swarm.bus import SwarmBus, parse_broker_url
from companion.swarm.codec import StateMsg, StatusMsg
from companion.swarm.topics import Topics
from companion.testing import Deadlock, FakeVehicle, InMemoryBus, VirtualClock, wait_until

pytestmark = pytest.mark.timeout(30)


def test_the_clock_jumps_to_the_next_deadline_and_keeps_their_order() -> None:
    clock = VirtualClock()
    woke: list[tuple[str, float]] = []

    async def sleeper(name: str, s: float) -> None:
        await asyncio.sleep(s)
        woke.append((name, clock.time()))

    async def main() -> None:
        async with asyncio.TaskGroup() as tg:
            tg.create_task(sleeper("hour", 3600.0))
            tg.create_task(sleeper("second", 1.0))
        with pytest.raises(TimeoutError):
            async with asyncio.timeout(30.0):
                await asyncio.Event().wait()

    clock.run(main())
    assert woke == [("second", pytest.approx(1.0)), ("hour", pytest.approx(3600.0))]
    assert clock.time() == pytest.approx(3630.0)


def test_waiting_for_ever_with_no_deadline_is_a_deadlock_not_a_hang() -> None:
    clock = VirtualClock(deadlock_s=0.05)
    with pytest.raises(Deadlock):
        clock.run(asyncio.Event().wait())


def _bus(broker: InMemoryBus, vid: str, sources: list[str]) -> SwarmBus:
    url = parse_broker_url("mqtt://127.0.0.1:1883")  # never dialled: the transport stands in
    return SwarmBus(url, Topics("m"), vid, sources, transport=broker, backoff_min_s=0.1)


def test_the_broker_keeps_retained_statuses_and_publishes_a_killed_clients_will() -> None:
    broker = InMemoryBus()

    async def main() -> None:
        async with _bus(broker, "L", ["F1"]) as lead:
            assert await lead.wait_connected(1.0)
            lead.set_status(StatusMsg("L", True, "go", 5.0))
            assert await lead.flush_status(1.0)
            async with _bus(broker, "F1", ["L"]) as f1:  # subscribes after: gets the retained
                await wait_until(lambda: "L" in f1.statuses, 1.0, "L's retained status")
                assert f1.statuses["L"].phase == "go" and f1.statuses["L"].online
                lead.publish_state(
                    StateMsg("L", 1, 6.0, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0), "go", True, False, None)
                )
                await wait_until(lambda: "L" in f1.neighbours, 1.0, "L's state")
                assert f1.neighbours["L"].q_m == (1.0, 2.0, 3.0)
                broker.kill("L")
                await wait_until(lambda: not f1.statuses["L"].online, 1.0, "L's will")
                assert f1.statuses["L"].detail == "lost"
                await asyncio.sleep(1.0)
                assert not lead.connected, "a killed vehicle cannot connect again"
                broker.revive("L")
                await wait_until(lambda: lead.connected, 5.0, "L back")
                assert lead.counters["connects"] == 2, "one reconnect, after refusals"
            # F1 left cleanly: its retained status stays what it last said (no will)
            assert broker.status("m", "F1") is not None

    VirtualClock().run(main())


def test_the_fake_vehicle_takes_off_follows_setpoints_and_lands() -> None:
    v = FakeVehicle()
    assert v.arm() == 0 and v.takeoff(5.0) == 0 and v.mode == "AUTO.TAKEOFF"
    for _ in range(500):
        v.step(0.02)
    assert v.mode == "AUTO.LOITER" and v.pos_ned_m[2] == pytest.approx(-5.0, abs=0.1)
    assert v.set_mode("OFFBOARD") == 1, "refused without a setpoint stream"
    v.setpoint(np.array([2.0, 0.0, 0.0]), np.zeros(3))
    assert v.set_mode("OFFBOARD") == 0
    for _ in range(100):
        v.setpoint(np.array([2.0, 0.0, 0.0]), np.zeros(3))
        v.step(0.02)
    assert v.vel_ned_m_s[0] == pytest.approx(2.0, abs=0.05)
    for _ in range(100):  # the setpoints stop: PX4's offboard loss holds
        v.step(0.02)
    assert v.mode == "AUTO.LOITER" and abs(v.vel_ned_m_s[0]) < 0.1
    assert v.set_mode("AUTO.LAND") == 0
    for _ in range(500):
        v.step(0.02)
    assert not v.armed and v.pos_ned_m[2] == 0.0
