"""The swarm bus against real brokers: state, retained status, last-will, garbage, reconnect."""

from __future__ import annotations

import asyncio
import dataclasses
import os
import signal
import sys
import textwrap

import aiomqtt
import pytest

from companion.swarm.bus import SwarmBus, parse_broker_url
from companion.swarm.codec import StateMsg, StatusMsg
from companion.swarm.topics import Topics
from tests.companion.conftest import Mosquitto
from tests.support import wait_until

TOPICS = Topics("bustest")


def state(vid: str, t: float, seq: int = 1) -> StateMsg:
    return StateMsg(vid, seq, t, (1.0, 2.0, 3.0), (0.5, 0.0, 0.0), "go", True, False, None)


async def exchange(url: str) -> None:
    b = parse_broker_url(url)
    async with (
        SwarmBus(b, TOPICS, "L", ["F1"]) as lead,
        SwarmBus(b, TOPICS, "F1", ["L"]) as fol,
        SwarmBus(b, TOPICS, "F2", ["F1"]) as other,
    ):
        for bus in (lead, fol, other):
            assert await bus.wait_connected(10.0)
        lead.set_status(StatusMsg("L", True, "wait_swarm", 100.0))
        t = 100.0

        def got_leader() -> bool:
            nonlocal t
            t += 0.1
            lead.publish_state(state("L", t))
            return "L" in fol.neighbours

        await wait_until(got_leader, 10.0, "F1 hears L's state")
        await wait_until(lambda: "L" in other.statuses, 10.0, "F2 sees L's retained status")
        assert "L" not in other.neighbours, "F2 does not subscribe to L's state (not a neighbour)"
        # garbage and impostors on the leader's topic are counted, not fatal
        async with aiomqtt.Client(b.host, b.port) as raw:
            await raw.publish(TOPICS.state("L"), b"\x00\xffnot json", qos=1)
            await raw.publish(TOPICS.state("L"), b'{"ver":1,"kind":"state","id":"L"}', qos=1)
            await raw.publish(
                TOPICS.cmd, b'{"ver":1,"kind":"cmd","cmd":"explode","from":"x"}', qos=1
            )
            await raw.publish(TOPICS.cmd, b'{"ver":1,"kind":"cmd","cmd":"hold","from":"op"}', qos=1)
        await wait_until(lambda: fol.counters["malformed"] >= 3, 10.0, "malformed counted")
        await wait_until(lambda: bool(fol._commands), 10.0, "hold command received")
        assert [c.command for c in fol.take_commands()] == ["hold"]
        # stale states are dropped from the fresh view and counted
        last = fol.neighbours["L"].t_s
        assert "L" in fol.fresh_neighbours(lambda _vid, st: last + 0.5 - st.t_s, 1.0)
        assert fol.fresh_neighbours(lambda _vid, st: last + 5.0 - st.t_s, 1.0) == {}
        assert fol.fresh_neighbours(lambda _vid, st: last + 6.0 - st.t_s, 1.0) == {}
        assert fol.counters["stale"] == 1, "counted once while it stays stale"
        assert "L" in fol.neighbours, "the last known state is kept"


async def test_bus_over_mosquitto(mosquitto: Mosquitto) -> None:
    await exchange(mosquitto.url)


async def test_bus_over_the_embedded_broker(amqtt_broker: str) -> None:
    await exchange(amqtt_broker)


async def test_a_bus_takes_the_states_of_near_vehicles_whatever_the_graph(
    mosquitto: Mosquitto,
) -> None:
    """Issue 11 item 5: F1 (graph neighbour L only) takes F2's states while F2 is within its
    near radius (F2's status says where it is), and lets go of them once F2 is far."""
    b = parse_broker_url(mosquitto.url)
    async with (
        SwarmBus(b, TOPICS, "F1", ["L"], near_m=30.0) as f1,
        SwarmBus(b, TOPICS, "F2", ["L"]) as f2,
    ):
        assert await f1.wait_connected(10.0) and await f2.wait_connected(10.0)
        t, x = 300.0, 10.0

        def f2_flies() -> None:
            nonlocal t
            t += 0.1
            f1.publish_state(dataclasses.replace(state("F1", t), q_m=(0.0, 0.0, 3.0)))
            f2.publish_state(dataclasses.replace(state("F2", t), q_m=(x, 0.0, 3.0)))
            f2.set_status(StatusMsg("F2", True, "go", round(t)))  # once a second, as companions

        def heard() -> bool:
            f2_flies()
            return "F2" in f1.neighbours

        await wait_until(heard, 15.0, "F1 hears F2, which is near though not a neighbour")
        assert f1.statuses["F2"].q_m == (10.0, 0.0, 3.0), "the status says where F2 is"
        assert f1.near == {"F2"}
        x = 500.0

        def gone() -> bool:
            f2_flies()
            return "F2" not in f1.neighbours and not f1.near

        await wait_until(gone, 15.0, "F1 lets go of F2 once it is far")
        assert "F1" not in f2.neighbours, "F2 has no near radius: its graph only"


def test_a_near_vehicles_states_are_thinned_to_about_ten_a_second() -> None:
    """Beyond the sources, a state less than 0.09 s (its stamp) after the one taken is skipped
    before its signature is checked (10 Hz passes, lockstep's 25 Hz every third); a source's
    never is."""
    from companion.swarm.codec import encode_state

    bus = SwarmBus(parse_broker_url("mqtt://127.0.0.1:1883"), TOPICS, "F1", ["L"], near_m=30.0)
    bus.near.add("F2")
    bus.neighbours["F2"] = state("F2", 100.0)
    bus.neighbours["L"] = state("L", 100.0)
    for t, skipped in (
        (100.04, True),
        (100.08, True),
        (100.1, False),
        (100.12, False),
        (99.0, False),
    ):
        assert bus._thinned("F2", encode_state(state("F2", t))) is skipped, t
    bus._on_state(TOPICS.state("F2"), "F2", encode_state(state("F2", 100.04, seq=2)))
    bus._on_state(TOPICS.state("L"), "L", encode_state(state("L", 100.04, seq=2)))
    assert bus.counters["thinned"] == 1 and bus.neighbours["F2"].t_s == 100.0
    assert bus.neighbours["L"].t_s == 100.04
    bus._on_state(TOPICS.state("F2"), "F2", encode_state(state("F2", 100.12, seq=3)))
    assert bus.neighbours["F2"].t_s == 100.12


async def test_last_will_marks_a_killed_vehicle_offline(mosquitto: Mosquitto) -> None:
    script = textwrap.dedent(
        f"""
        import asyncio
        from companion.swarm.bus import SwarmBus, parse_broker_url
        from companion.swarm.codec import StatusMsg
        from companion.swarm.topics import Topics
        async def main():
            async with SwarmBus(parse_broker_url({mosquitto.url!r}), Topics("bustest"), "F9", []) as b:
                await b.wait_connected(10)
                b.set_status(StatusMsg("F9", True, "go", 1.0))
                await b.flush_status(5)
                print("UP", flush=True)
                await asyncio.sleep(60)
        asyncio.run(main())
        """
    )
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-c", script, stdout=asyncio.subprocess.DEVNULL
    )
    try:
        async with SwarmBus(parse_broker_url(mosquitto.url), TOPICS, "L", []) as lead:
            assert await lead.wait_connected(10.0)
            await wait_until(
                lambda: (s := lead.statuses.get("F9")) is not None and s.online, 15.0, "F9 online"
            )
            os.kill(proc.pid, signal.SIGKILL)
            await wait_until(
                lambda: not lead.statuses["F9"].online, 20.0, "F9's last-will (offline)"
            )
            assert lead.statuses["F9"].detail == "lost"
    finally:
        if proc.returncode is None:
            proc.kill()
        await proc.wait()


async def test_broker_restart_is_rejoined(tmp_path: object, mosquitto: Mosquitto) -> None:
    b = parse_broker_url(mosquitto.url)
    async with SwarmBus(b, TOPICS, "L", ["F1"]) as lead, SwarmBus(b, TOPICS, "F1", ["L"]) as fol:
        assert await lead.wait_connected(10.0) and await fol.wait_connected(10.0)
        mosquitto.stop()
        await wait_until(lambda: not lead.connected and not fol.connected, 15.0, "disconnect seen")
        mosquitto.start()
        t = 200.0

        def flowing() -> bool:
            nonlocal t
            t += 0.1
            lead.publish_state(state("L", t))
            return "L" in fol.neighbours and fol.neighbours["L"].t_s > 200.0

        await wait_until(flowing, 20.0, "states flow again after the broker restart")
        assert lead.counters["connects"] >= 2 and fol.counters["disconnects"] >= 1


@pytest.mark.parametrize("bad", ["mqtt://host", "tcp://h:1", "mqtt://h:0"])
def test_bad_broker_url(bad: str) -> None:
    from companion.errors import UsageError

    with pytest.raises(UsageError, match="mqtt://HOST:PORT"):
        parse_broker_url(bad)
