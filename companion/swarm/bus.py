"""The swarm bus client: aiomqtt with reconnect and backoff, retained status, last-will."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from types import TracebackType
from typing import Self

import aiomqtt

from companion.errors import MalformedMessage, UsageError
from companion.swarm.codec import (
    CommandMsg,
    StateMsg,
    StatusMsg,
    decode_command,
    decode_state,
    decode_status,
    encode_command,
    encode_state,
    encode_status,
)
from companion.swarm.topics import Topics

log = logging.getLogger(__name__)

_BROKER = re.compile(r"^mqtt://(?P<host>[A-Za-z0-9.\-]+):(?P<port>\d{1,5})$")


@dataclass(frozen=True, slots=True)
class BrokerUrl:
    host: str
    port: int

    def __str__(self) -> str:
        return f"mqtt://{self.host}:{self.port}"


def parse_broker_url(text: str) -> BrokerUrl:
    m = _BROKER.match(text)
    if m is None or not 0 < int(m["port"]) < 65536:
        raise UsageError(f"broker URL {text!r}: expected mqtt://HOST:PORT")
    return BrokerUrl(m["host"], int(m["port"]))


class SwarmBus:
    """One vehicle's view of the swarm bus.

    Publishes this vehicle's state (latest value wins) and a retained status whose last-will
    says offline; subscribes to the states of ``state_sources`` only (its graph neighbours and
    the leader), to every vehicle's status and to the command topic. The connection is
    re-established with exponential backoff whenever the broker goes away. Malformed, stale and
    out-of-order messages are dropped and counted, never raised.
    """

    def __init__(
        self,
        broker: BrokerUrl,
        topics: Topics,
        vehicle_id: str,
        state_sources: Iterable[str],
        *,
        backoff_min_s: float = 0.1,
        backoff_max_s: float = 2.0,
        keepalive_s: int = 5,
        client_prefix: str = "iapf",
    ) -> None:
        self._broker = broker
        self._topics = topics
        self._id = vehicle_id
        self._sources = frozenset(state_sources) - {vehicle_id}
        self._backoff = (backoff_min_s, backoff_max_s)
        self._keepalive = keepalive_s
        self._client_id = f"{client_prefix}-{topics.mission}-{vehicle_id}"
        self._entered = False
        self._task: asyncio.Task[None] | None = None
        self._tg: asyncio.TaskGroup | None = None
        self._out_state: StateMsg | None = None
        self._out_event = asyncio.Event()
        self._status = StatusMsg(vehicle_id, True, "connect", None)
        self._status_dirty = asyncio.Event()
        self._status_sent = asyncio.Event()
        self._connected = asyncio.Event()
        self._state_in = asyncio.Event()  # set on every neighbour state taken in
        self.neighbours: dict[str, StateMsg] = {}  # the newest state of each source, kept
        self._stale: set[str] = set()
        self.statuses: dict[str, StatusMsg] = {}
        self._commands: list[CommandMsg] = []
        self.counters: dict[str, int] = {
            "published": 0,
            "received": 0,
            "malformed": 0,
            "stale": 0,
            "out_of_order": 0,
            "unexpected": 0,
            "connects": 0,
            "disconnects": 0,
        }

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    async def __aenter__(self) -> Self:
        if self._entered:
            raise RuntimeError("SwarmBus is not re-entrant")
        self._entered = True
        self._tg = asyncio.TaskGroup()
        await self._tg.__aenter__()
        self._task = self._tg.create_task(self._run())
        return self

    async def __aexit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        assert self._tg is not None and self._task is not None
        self._task.cancel()
        # the body's own exception propagates as it is (not wrapped in an ExceptionGroup)
        await self._tg.__aexit__(None, None, None)

    async def wait_connected(self, timeout_s: float) -> bool:
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(timeout_s):
                await self._connected.wait()
        return self.connected

    # -- what the runtime calls -----------------------------------------------------------

    def publish_state(self, msg: StateMsg) -> None:
        """Queue ``msg`` for publishing; a newer state replaces one not yet sent."""
        self._out_state = msg
        self._out_event.set()

    def set_status(self, status: StatusMsg) -> None:
        if status != self._status:
            self._status = status
            self._status_sent.clear()
            self._status_dirty.set()

    async def flush_status(self, timeout_s: float) -> bool:
        """Wait (bounded) until the latest status has gone to the broker; False if it has not."""
        if not self.connected:
            return False
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(timeout_s):
                while self._status_dirty.is_set() or not self._status_sent.is_set():
                    self._status_sent.clear()
                    await self._status_sent.wait()
                return True
        return False

    async def wait_states(self, ready: Callable[[], bool], timeout_s: float) -> bool:
        """Wait until ``ready()`` holds, checked again on every neighbour state taken in;
        False when ``timeout_s`` passed first (lockstep: the neighbours' states of a step)."""
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(timeout_s):
                while not ready():
                    self._state_in.clear()
                    await self._state_in.wait()
        return ready()

    def take_commands(self) -> list[CommandMsg]:
        out, self._commands = self._commands, []
        return out

    def fresh_neighbours(
        self, age_s: Callable[[str, StateMsg], float], max_age_s: float
    ) -> dict[str, StateMsg]:
        """Neighbour states whose ``age_s(vehicle_id, state)`` is at most ``max_age_s``. A state
        going stale is counted once and kept in ``neighbours`` (the last known state of a
        vehicle that went silent)."""
        out: dict[str, StateMsg] = {}
        for vid, st in self.neighbours.items():
            if age_s(vid, st) > max_age_s:
                if vid not in self._stale:
                    self._stale.add(vid)
                    self.counters["stale"] += 1
            else:
                self._stale.discard(vid)
                out[vid] = st
        return out

    async def publish_command(self, cmd: CommandMsg) -> None:
        """Publish a swarm command (QoS 1) once connected."""
        await self._connected.wait()
        assert self._client is not None
        await self._client.publish(self._topics.cmd, encode_command(cmd), qos=1)

    # -- the connection -------------------------------------------------------------------

    _client: aiomqtt.Client | None = None

    async def _run(self) -> None:
        delay = self._backoff[0]
        while True:
            will = aiomqtt.Will(
                self._topics.status(self._id),
                encode_status(StatusMsg(self._id, False, self._status.phase, None, "lost")),
                qos=1,
                retain=True,
            )
            try:
                async with aiomqtt.Client(
                    self._broker.host,
                    self._broker.port,
                    identifier=self._client_id,
                    will=will,
                    keepalive=self._keepalive,
                    timeout=2.0,
                ) as client:
                    self._client = client
                    await client.subscribe(self._topics.all_status, qos=1)
                    await client.subscribe(self._topics.cmd, qos=1)
                    for vid in sorted(self._sources):
                        await client.subscribe(self._topics.state(vid), qos=0)
                    self.counters["connects"] += 1
                    log.info("%s: connected to %s", self._id, self._broker)
                    delay = self._backoff[0]
                    self._status_dirty.set()
                    self._connected.set()
                    async with asyncio.TaskGroup() as tg:
                        tg.create_task(self._publisher(client))
                        tg.create_task(self._status_publisher(client))
                        async for message in client.messages:
                            self._on_message(str(message.topic), message.payload)
            except* aiomqtt.MqttError as eg:
                self._connected.clear()
                self._client = None
                self.counters["disconnects"] += 1
                log.warning(
                    "%s: broker %s unavailable (%s); retrying in %.1f s",
                    self._id,
                    self._broker,
                    eg.exceptions[0],
                    delay,
                )
            await asyncio.sleep(delay)
            delay = min(2 * delay, self._backoff[1])

    async def _publisher(self, client: aiomqtt.Client) -> None:
        topic = self._topics.state(self._id)
        while True:
            await self._out_event.wait()
            self._out_event.clear()
            msg = self._out_state
            if msg is not None:
                await client.publish(topic, encode_state(msg), qos=0)
                self.counters["published"] += 1

    async def _status_publisher(self, client: aiomqtt.Client) -> None:
        topic = self._topics.status(self._id)
        while True:
            await self._status_dirty.wait()
            self._status_dirty.clear()
            await client.publish(topic, encode_status(self._status), qos=1, retain=True)
            if not self._status_dirty.is_set():
                self._status_sent.set()

    def _on_message(self, topic: str, payload: object) -> None:
        self.counters["received"] += 1
        parsed = self._topics.parse(topic)
        if parsed is None or not isinstance(payload, bytes | bytearray):
            self.counters["unexpected"] += 1
            return
        vid, kind = parsed
        try:
            if kind == "state":
                st = decode_state(bytes(payload))
                if st.vehicle_id != vid or vid not in self._sources:
                    raise MalformedMessage(f"state of {st.vehicle_id!r} on {topic}")
                prev = self.neighbours.get(vid)
                if prev is not None and st.t_s <= prev.t_s:
                    self.counters["out_of_order"] += 1
                    return
                self.neighbours[vid] = st
                self._state_in.set()
            elif kind == "status":
                if not payload:
                    self.statuses.pop(vid, None)  # retained value cleared
                    return
                su = decode_status(bytes(payload))
                if su.vehicle_id != vid:
                    raise MalformedMessage(f"status of {su.vehicle_id!r} on {topic}")
                before = self.statuses.get(vid)
                if not su.online and before is not None and before.detail.startswith("exited"):
                    return  # a last-will racing a clean exit (some brokers send both)
                self.statuses[vid] = su
            else:
                self._commands.append(decode_command(bytes(payload)))
        except MalformedMessage as exc:
            self.counters["malformed"] += 1
            log.debug("%s: dropped message on %s: %s", self._id, topic, exc)
