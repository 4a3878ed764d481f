"""InMemoryBus: an MQTT broker in memory, the swarm bus's transport for in-process tests.

Several companions in one event loop share one ``InMemoryBus``; each one's ``SwarmBus`` connects
to it as to a broker (``SwarmBus(..., transport=bus)``, or ``Companion(bus_transport=bus)``),
so everything the runtime uses of the bus — retained status, last-will, commands, the
neighbours' states with their freshness and ages, the drop counters, reconnects — is the real
SwarmBus code, over a broker that delivers at once and in order. What a broker does that
matters here is kept: retained messages (given to each new subscription, an empty payload
clears), ``+``/``#`` filters, and the will published when a connection ends without a clean
disconnect (``kill``). A broker outage is ``outage()`` ... ``restore()``.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator
from dataclasses import dataclass, field

import aiomqtt

from companion.swarm import codec
from companion.swarm.codec import Command, CommandMsg, StatusMsg
from companion.swarm.topics import Topics


@dataclass(frozen=True, slots=True)
class Message:
    """One message as a subscriber takes it (aiomqtt.Message's two fields the bus reads)."""

    topic: str
    payload: bytes


def matches(pattern: str, topic: str) -> bool:
    """Whether MQTT topic filter ``pattern`` (with ``+`` and ``#``) matches ``topic``."""
    pp, tt = pattern.split("/"), topic.split("/")
    for i, p in enumerate(pp):
        if p == "#":
            return True
        if i >= len(tt) or (p != "+" and p != tt[i]):
            return False
    return len(pp) == len(tt)


@dataclass(eq=False)
class _Client:
    broker: InMemoryBus
    client_id: str
    will: aiomqtt.Will
    subscriptions: list[str] = field(default_factory=list)
    inbox: asyncio.Queue[Message | None] = field(default_factory=asyncio.Queue)
    dropped: bool = False

    @property
    def vehicle(self) -> str:
        """The vehicle whose status topic the will is on (iapf/<mission>/<id>/status)."""
        parts = str(self.will.topic).split("/")
        return parts[-2] if len(parts) >= 2 else ""

    def _check(self) -> None:
        if self.dropped:
            raise aiomqtt.MqttError(f"{self.client_id}: connection to the in-memory broker lost")

    async def subscribe(self, topic: str, qos: int = 0) -> None:
        self._check()
        self.subscriptions.append(topic)
        for t, payload in self.broker.retained.items():
            if matches(topic, t):
                self.inbox.put_nowait(Message(t, payload))

    async def unsubscribe(self, topic: str) -> None:
        self._check()
        with contextlib.suppress(ValueError):
            self.subscriptions.remove(topic)

    async def publish(self, topic: str, payload: bytes, qos: int = 0, retain: bool = False) -> None:
        self._check()
        self.broker.route(topic, bytes(payload), retain)

    @property
    def messages(self) -> AsyncIterator[Message]:
        return self._messages()

    async def _messages(self) -> AsyncIterator[Message]:
        while True:
            msg = await self.inbox.get()
            if msg is None:
                self._check()
                continue
            yield msg


class InMemoryBus:
    """The broker; ``connect`` is the BusTransport method SwarmBus calls."""

    def __init__(self) -> None:
        self.retained: dict[str, bytes] = {}
        self._clients: list[_Client] = []
        self._down = False
        self._killed: set[str] = set()
        self.published = 0

    # -- the transport ----------------------------------------------------------------------

    def connect(
        self, client_id: str, will: aiomqtt.Will, keepalive_s: int = 5
    ) -> contextlib.AbstractAsyncContextManager[_Client]:
        return self._session(client_id, will)

    @contextlib.asynccontextmanager
    async def _session(self, client_id: str, will: aiomqtt.Will) -> AsyncIterator[_Client]:
        client = _Client(self, client_id, will)
        if self._down or client.vehicle in self._killed:
            raise aiomqtt.MqttError("in-memory broker: connection refused")
        self._clients.append(client)
        try:
            yield client
        finally:
            if client in self._clients:  # a clean disconnect: no will
                self._clients.remove(client)

    def route(self, topic: str, payload: bytes, retain: bool) -> None:
        """Deliver a message to every matching subscription, keep it if retained."""
        self.published += 1
        if retain:
            if payload:
                self.retained[topic] = payload
            else:
                self.retained.pop(topic, None)
        for c in list(self._clients):
            if any(matches(s, topic) for s in c.subscriptions):
                c.inbox.put_nowait(Message(topic, payload))

    def _drop(self, client: _Client, *, will: bool) -> None:
        if client in self._clients:
            self._clients.remove(client)
        client.dropped = True
        client.inbox.put_nowait(None)  # wakes its reader, which raises MqttError
        if will:
            payload = self.will_payload(client.will)
            self.route(str(client.will.topic), payload, bool(client.will.retain))

    @staticmethod
    def will_payload(will: aiomqtt.Will) -> bytes:
        p = will.payload
        return p if isinstance(p, bytes) else str(p or "").encode()

    # -- knobs ------------------------------------------------------------------------------

    def kill(self, vehicle_id: str) -> None:
        """The vehicle's connection dies (its companion killed, its radio gone): the broker
        publishes its will; it cannot connect again until ``revive``."""
        self._killed.add(vehicle_id)
        for c in [c for c in self._clients if c.vehicle == vehicle_id]:
            self._drop(c, will=True)

    def revive(self, vehicle_id: str) -> None:
        self._killed.discard(vehicle_id)

    def outage(self, *, keep_retained: bool = False) -> None:
        """The broker goes away: every connection drops (no wills: the broker is gone) and
        nobody connects until ``restore``; retained messages are lost unless kept."""
        self._down = True
        for c in list(self._clients):
            self._drop(c, will=False)
        if not keep_retained:
            self.retained.clear()

    def restore(self) -> None:
        self._down = False

    def command(
        self, mission: str, command: Command, *, vehicle: str | None = None, sender: str = "test"
    ) -> None:
        """Publish a swarm command (unsigned: the companions must run insecure)."""
        cmd = CommandMsg(command, sender, None, vehicle)
        self.route(Topics(mission).cmd, codec.dumps(codec.command_body(cmd)), False)

    def status(self, mission: str, vehicle_id: str) -> StatusMsg | None:
        """The retained status of a vehicle (unsigned), None when there is none."""
        raw = self.retained.get(Topics(mission).status(vehicle_id))
        return None if raw is None else codec.status_from(codec.load(raw, "status"))

    @property
    def connected(self) -> list[str]:
        """The vehicles connected now."""
        return [c.vehicle for c in self._clients]
