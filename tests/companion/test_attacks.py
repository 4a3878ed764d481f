"""Attacks on the swarm bus during a real flight (emulator, companions, mosquitto): none of them
changes what a vehicle does, each is counted, and the mission succeeds.

The attacker reaches the broker (it allows anonymous clients, as a careless field setup would)
and holds a stolen follower key; it has neither the operator's key nor the leader's.
"""

from __future__ import annotations

import asyncio
import secrets
import signal
from pathlib import Path

import aiomqtt
import pytest

from companion.fly.merge import read_events
from companion.security.config import SecurityOptions, bus_auth
from companion.security.keys import OPERATOR
from companion.swarm import codec
from companion.swarm.topics import Topics
from tests.companion.conftest import Mosquitto
from tests.companion.test_flight import Watch, end_event, finish, start_run, summary
from tests.support import wait_until

T = Topics("demo")
IDS = ("L", "F1", "F2")


async def attack(port: int, keys: Path) -> None:
    """Everything at once, from strangers and from the holder of F2's key."""
    land = codec.command_body(codec.CommandMsg("land", OPERATOR))
    future = codec.state_body(
        codec.StateMsg("L", 10**9, 1e12, (50.0, 30.0, 15.0), (0.0, 0.0, 0.0), "go", True,
                       False, None)
    )  # fmt: skip
    stolen = bus_auth(SecurityOptions(keys / "F2.key", keys / "swarm.keys"), "F2", IDS)
    assert stolen is not None and stolen.signer is not None
    async with aiomqtt.Client("127.0.0.1", port, identifier=f"x-{secrets.token_hex(4)}") as raw:
        # 1. an anonymous, unsigned land
        await raw.publish(T.cmd, codec.dumps(land), qos=1)
        # 2. a land signed with a vehicle's (stolen) key: only the operator's key commands
        await raw.publish(T.cmd, stolen.signer.seal(T.cmd, land), qos=1)
        # 3. the leader's state stamped 10^12 s ahead, unsigned and signed with F2's key
        await raw.publish(T.state("L"), codec.dumps(future), qos=1)
        await raw.publish(T.state("L"), stolen.signer.seal(T.state("L"), future), qos=1)
        # 4. deep JSON on every swarm topic
        for topic in (T.state("L"), T.status("L"), T.cmd, T.state("F1")):
            await raw.publish(topic, b"[" * 100_000, qos=1)
            await raw.publish(topic, b"[" * 3000, qos=1)
    # 5. a client-id flood: the old predictable ids and random ones, over and over
    for k in range(20):
        for cid in (f"iapf-demo-{IDS[k % 3]}", f"iapf-demo-{IDS[k % 3]}-{secrets.token_hex(6)}"):
            async with aiomqtt.Client("127.0.0.1", port, identifier=cid):
                pass


@pytest.mark.timeout(400)
async def test_attacks_on_the_bus_change_nothing(tmp_path: Path, mosquitto: Mosquitto) -> None:
    out = tmp_path / "run"
    proc = await start_run(out, "--broker", mosquitto.url)
    watch = Watch(mosquitto.url)
    try:
        async with asyncio.TaskGroup() as tg:
            w = tg.create_task(watch.run())
            await wait_until(lambda: watch.phase("L") == "go", 60.0, "leader in go")
            await attack(mosquitto.port, out / "keys")
            rc, text = await finish(proc, 300.0)
            w.cancel()
    finally:
        if proc.returncode is None:  # the test failed early: stop the run (it holds the vehicles)
            proc.send_signal(signal.SIGINT)
            await proc.wait()
    assert rc == 0, text  # the mission succeeded
    for vid in IDS:
        phases = [e["phase"] for e in read_events(out / "vehicles" / vid) if e["event"] == "phase"]
        assert "land" not in phases and "hold" not in phases[:-2], (vid, phases)
        bus = end_event(out, vid)["counters"]["bus"]
        assert bus["connects"] == 1, f"{vid} was knocked off the broker: {bus}"
        assert bus["dropped_unsigned"] >= 2, bus  # the land and the deep 3000 '[' on cmd
        assert bus["dropped_bad_signature"] >= 1, bus  # the land signed with F2's key
        assert bus["dropped_too_large"] >= 1, bus
    followers = [end_event(out, v)["counters"]["bus"] for v in ("F1", "F2")]
    # F2 does not verify its own forged leader state differently: F2's key is not L's
    assert all(b["dropped_bad_signature"] >= 2 for b in followers), followers
    s = summary(out)
    assert all(s["swarm_bus"][v]["signed"] for v in IDS)
    assert all(s["swarm_bus"][v]["dropped"].get("unsigned", 0) >= 2 for v in IDS)
