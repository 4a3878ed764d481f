"""Fakes for running companions in-process: a vehicle link, a broker and a clock (as httpx ships
MockTransport, trio a fake clock).

- ``FakeVehicleLink`` implements ``companion.mavlink.api.VehicleLink`` over ``FakeVehicle``, a
  point-mass multicopter with PX4's (or ArduCopter's) modes, stepped on the event loop's clock.
  Knobs: ``refuse``, ``drop_ack``, ``drop_command``, ``inject_nan``, ``go_silent``; it records
  every command attempt (``commands``) and setpoint (``setpoints``).
- ``InMemoryBus`` is an MQTT broker in memory (retained messages, last-wills, ``kill``,
  ``outage``): the swarm bus's transport, so the runtime's own ``SwarmBus`` runs over it.
- ``VirtualClock`` runs a program on an event loop whose time jumps to the next deadline as
  soon as every task waits (trio's autojump clock): the companions' loops, deadlines, the fake
  vehicles' physics and telemetry all run on it, so a minute of flight takes a fraction of a
  second of CPU and a run is deterministic whatever the machine's load. Give the companions
  the clock too (``Companion(clock=clock.time)``): their wall-time rules then run on it.
- ``InProcessSwarm`` wires one ``Companion`` per vehicle of a mission to these.

A test of a whole mission::

    from companion.mission import load_mission
    from companion.security.config import SecurityOptions
    from companion.testing import InProcessSwarm, VirtualClock

    def test_the_demo_arrives() -> None:
        clock = VirtualClock()
        swarm = InProcessSwarm(load_mission("missions/demo.yaml"), clock=clock.time,
                               security=SecurityOptions(insecure=True))  # the bus unsigned
        assert clock.run(swarm.run()) == {"L": 0, "F1": 0, "F2": 0}
        assert swarm.phases("L")[-3:] == ["arrived", "hold", "done"]
        assert swarm.links["L"].seen("mode")[-1].arg == "AUTO.LOITER"

Turn a knob before ``run`` (``swarm.links["L"].refuse("arm")``) or from a task running beside
it (``await wait_until(lambda: ..., 60.0)`` then ``swarm.links["L"].go_silent()``).
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable

from companion.errors import WaitTimeout
from companion.testing.bus import InMemoryBus
from companion.testing.clock import Deadlock, VirtualClock
from companion.testing.link import FakeVehicleLink, SentCommand, SentSetpoint
from companion.testing.swarm import InProcessSwarm, start_origin
from companion.testing.vehicle import FakeVehicle

__all__ = [
    "Deadlock",
    "FakeVehicle",
    "FakeVehicleLink",
    "InMemoryBus",
    "InProcessSwarm",
    "SentCommand",
    "SentSetpoint",
    "VirtualClock",
    "start_origin",
    "wait_until",
]


async def wait_until(predicate: Callable[[], bool], timeout_s: float, what: str = "") -> None:
    """Until ``predicate()`` holds, checked every 10 ms of loop time; WaitTimeout naming
    ``what`` after ``timeout_s`` (on a VirtualClock, both are virtual)."""
    try:
        async with asyncio.timeout(timeout_s):
            while True:
                if predicate():
                    return
                await asyncio.sleep(0.01)
    except TimeoutError:
        raise WaitTimeout(f"{what or 'condition'} within {timeout_s:g} s") from None
