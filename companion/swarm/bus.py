"""The swarm bus client: aiomqtt with reconnect and backoff, retained status, last-will.

The policy (what is subscribed, kept, dropped and counted, reconnects) is here; the MQTT
connection itself is behind ``BusTransport``, a one-method transport: an aiomqtt client by
default, or any broker with the same shape, e.g. the in-memory one that companion.testing
ships for in-process tests (as httpx ships MockTransport).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import re
from collections.abc import AsyncIterator, Callable, Iterable
from contextlib import AbstractAsyncContextManager
from types import TracebackType
from typing import Any, Protocol, Self

import aiomqtt
import paho.mqtt.client as paho

from companion.core.neighbourhood import near_vehicles
from companion.errors import BusFailed, MalformedMessage
from companion.security.envelope import BusAuth
from companion.security.keys import OPERATOR
from companion.swarm import codec
from companion.swarm.codec import CommandMsg, StateMsg, StatusMsg
from companion.swarm.topics import Topics
from companion.swarm.url import BrokerUrl, client_id, parse_broker_url

__all__ = ["BrokerUrl", "BusClient", "BusTransport", "SwarmBus", "parse_broker_url"]

log = logging.getLogger(__name__)

# counted by reason as dropped_<reason>; the sum is "malformed"
DROP_REASONS = (
    "invalid", "not_json", "too_large", "too_deep", "unsigned", "bad_signature",
    "unknown_sender", "replay", "future", "wrong_topic",
)  # fmt: skip


class BusMessage(Protocol):
    """One message taken from the broker (aiomqtt.Message has these)."""

    @property
    def topic(self) -> object: ...  # str() of it is the topic name

    @property
    def payload(self) -> object: ...


class BusClient(Protocol):
    """One connection to the broker, as the bus uses it (aiomqtt.Client has it). A broker
    outage is raised as ``aiomqtt.MqttError`` from any of these: the bus reconnects."""

    async def subscribe(self, topic: str, qos: int = 0) -> Any: ...

    async def unsubscribe(self, topic: str) -> Any: ...

    async def publish(
        self, topic: str, payload: bytes, qos: int = 0, retain: bool = False
    ) -> None: ...

    @property
    def messages(self) -> AsyncIterator[Any]: ...


class BusTransport(Protocol):
    """Connects to a broker: ``async with transport.connect(client_id, will) as client``;
    the broker publishes ``will`` if the connection ends without a clean disconnect."""

    def connect(
        self, client_id: str, will: aiomqtt.Will, keepalive_s: int
    ) -> AbstractAsyncContextManager[BusClient]: ...


#: how often the vehicles to listen to beyond the graph are looked at again [s]
NEAR_PERIOD_S = 0.25
#: a near vehicle's (not a source's) states are taken this far apart at least, on their stamps
#: [s]: the avoidance extrapolates them, and checking each signature is most of a state's cost.
#: States at the usual 10 Hz all pass (0.1 s apart, with jitter); lockstep's 25 Hz every third
NEAR_MIN_INTERVAL_S = 0.09
_STAMP = re.compile(rb'"t":(-?[0-9.eE+-]+)[,}]')


class _Client(aiomqtt.Client):
    """aiomqtt's client, each incoming message handed to ``deliver`` as paho reads it (in the
    event loop): aiomqtt's message iterator costs two tasks and an ``asyncio.wait`` per
    message, most of a companion's bus CPU. A message ``deliver`` raises on goes the iterator's
    way, so the error is raised in the bus loop as before; and were ``_on_message`` no longer
    aiomqtt's paho callback, every message would go that way (the same, slower)."""

    deliver: Callable[[str, bytes | bytearray], None] | None = None

    def _on_message(self, client: paho.Client, userdata: Any, message: paho.MQTTMessage) -> None:
        deliver = self.deliver
        if deliver is not None:
            try:
                deliver(message.topic, message.payload)
                return
            except Exception:  # re-raised in the bus loop, from the iterator
                pass
        super()._on_message(client, userdata, message)


class SwarmBus:
    """One vehicle's view of the swarm bus.

    Publishes this vehicle's state (latest value wins) and a retained status whose last-will
    says offline; subscribes to the states of ``state_sources`` (its graph neighbours and the
    leader), to every vehicle's status and to the command topic. With ``near_m`` it also
    takes the states of every other vehicle within ``near_m`` of its own newest state (judged
    on their states while it takes them, else on the position in their status, which it sends
    with its own: core/neighbourhood.py), the ones it has to avoid whatever the graph; a
    vehicle it lets go (farther than ``KEEP_FACTOR`` x ``near_m``) leaves ``neighbours``. The connection is
    re-established with exponential backoff whenever the broker goes away. Malformed, stale and
    out-of-order messages are dropped and counted, never raised.

    With ``auth`` every message it sends is signed and every message it takes must verify
    with the key of the vehicle whose topic it is on (commands: the operator's key), and be
    newer than the last one on that topic (security/envelope.py). ``future_limit(vid)`` is the
    latest state time to accept from ``vid`` now on our clock (None: no limit known yet); a
    state stamped later is dropped as ``future`` so it cannot hold back the real ones;
    ``on_stamp(vid, t_s)`` sees every authentic state's stamp first (the clock offset that
    limit comes from is measured on them all). ``vehicles`` are the mission's ids: statuses of others are not kept.
    ``transport`` connects to the broker (default: aiomqtt to ``broker``).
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
        auth: BusAuth | None = None,
        future_limit: Callable[[str], float | None] | None = None,
        on_stamp: Callable[[str, float], None] | None = None,
        vehicles: Iterable[str] | None = None,
        transport: BusTransport | None = None,
        near_m: float | None = None,
    ) -> None:
        self._broker = broker
        self._topics = topics
        self._id = vehicle_id
        self._sources = frozenset(state_sources) - {vehicle_id}
        self._backoff = (backoff_min_s, backoff_max_s)
        self._keepalive = keepalive_s
        self._client_id = client_id(client_prefix, topics.mission, vehicle_id)
        self._auth = auth
        self._tls = broker.tls_context()  # bad TLS files are a usage error now, not in the loop
        self._future_limit = future_limit
        self._on_stamp = on_stamp
        self._vehicles = None if vehicles is None else frozenset(vehicles)
        self._transport = transport
        self._near_m = near_m if near_m is not None and near_m > 0.0 else None
        self.near: set[str] = set()  # the vehicles beyond the sources whose states it takes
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
        # why the bus's loop ended (anything but a broker outage, which is retried): raised
        # by ``check`` and the waits, instead of the failure cancelling the owner's task
        self.failure: BusFailed | None = None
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
            "thinned": 0,
            "connects": 0,
            "disconnects": 0,
            **{f"dropped_{r}": 0 for r in DROP_REASONS},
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
        self._task = self._tg.create_task(self._guarded())
        return self

    async def __aexit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        assert self._tg is not None and self._task is not None
        self._task.cancel()
        # the body's own exception propagates as it is (not wrapped in an ExceptionGroup)
        await self._tg.__aexit__(None, None, None)

    def check(self) -> None:
        """Raise BusFailed if the bus's loop has failed."""
        if self.failure is not None:
            raise self.failure

    async def _guarded(self) -> None:
        try:
            await self._run()
        except Exception as exc:  # any failure but a broker outage (retried in _run)
            log.error("%s: swarm bus failed: %r", self._id, exc)
            self.failure = BusFailed(f"swarm bus to {self._broker} failed: {exc!r}")
            self._connected.clear()
            self._client = None
            for event in (self._state_in, self._status_sent):
                event.set()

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
                    if self.failure is not None:
                        return False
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
                    self.check()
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
        await self._client.publish(
            self._topics.cmd, self._seal(self._topics.cmd, codec.command_body(cmd)), qos=1
        )

    # -- the connection -------------------------------------------------------------------

    _client: BusClient | None = None

    def _connect(self, will: aiomqtt.Will) -> AbstractAsyncContextManager[BusClient]:
        if self._transport is not None:
            return self._transport.connect(self._client_id, will, self._keepalive)
        return _Client(
            self._broker.host,
            self._broker.port,
            identifier=self._client_id,
            username=self._broker.username,
            password=self._broker.password,
            tls_context=self._tls,
            will=will,
            keepalive=self._keepalive,
            timeout=2.0,
        )

    def _seal(self, topic: str, body: dict[str, Any], *, will: bool = False) -> bytes:
        if self._auth is None or self._auth.signer is None:
            return codec.dumps(body)
        return self._auth.signer.seal(topic, body, will=will)

    async def _run(self) -> None:
        delay = self._backoff[0]
        while True:
            status_topic = self._topics.status(self._id)
            lost = StatusMsg(self._id, False, self._status.phase, None, "lost")
            will = aiomqtt.Will(
                status_topic,
                self._seal(status_topic, codec.status_body(lost), will=True),
                qos=1,
                retain=True,
            )
            try:
                async with self._connect(will) as client:
                    self._client = client
                    self.near = set()
                    if isinstance(client, _Client):  # aiomqtt's; a test transport iterates
                        client.deliver = self._deliver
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
                        if self._near_m is not None:
                            tg.create_task(self._near_keeper(client, self._near_m))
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

    async def _publisher(self, client: BusClient) -> None:
        topic = self._topics.state(self._id)
        while True:
            await self._out_event.wait()
            self._out_event.clear()
            msg = self._out_state
            if msg is not None:
                await client.publish(topic, self._seal(topic, codec.state_body(msg)), qos=0)
                self.counters["published"] += 1

    async def _status_publisher(self, client: BusClient) -> None:
        topic = self._topics.status(self._id)
        while True:
            await self._status_dirty.wait()
            self._status_dirty.clear()
            status, own = self._status, self._out_state
            if status.online and own is not None and status.q_m is None:
                status = dataclasses.replace(status, q_m=own.q_m)
            body = codec.status_body(status)
            await client.publish(topic, self._seal(topic, body), qos=1, retain=True)
            if not self._status_dirty.is_set():
                self._status_sent.set()

    async def _near_keeper(self, client: BusClient, radius_m: float) -> None:
        """Take the states of the vehicles within ``radius_m`` beyond the sources, and let go
        of those that went away (``near_vehicles``), every NEAR_PERIOD_S."""
        while True:
            await asyncio.sleep(NEAR_PERIOD_S)
            own = self._out_state
            if own is None:
                continue
            positions = {}
            for vid, su in self.statuses.items():
                if vid == self._id or vid in self._sources:
                    continue
                st = self.neighbours.get(vid) if vid in self.near else None
                pos = st.q_m if st is not None else su.q_m
                if pos is not None:
                    positions[vid] = pos
            want = near_vehicles(own.q_m, positions, radius_m, self.near)
            for vid in sorted(want - self.near):
                await client.subscribe(self._topics.state(vid), qos=0)
                self.near.add(vid)
            for vid in sorted(self.near - want):
                self.near.discard(vid)  # its states in flight are now unexpected
                self.neighbours.pop(vid, None)
                self._stale.discard(vid)
                await client.unsubscribe(self._topics.state(vid))

    def _thinned(self, vid: str, payload: bytes) -> bool:
        """Whether this state of a near vehicle comes less than NEAR_MIN_INTERVAL_S after the
        one taken (on its stamp, read before the signature is checked: a wrong stamp can only
        make a state be skipped, as its sender could; what is taken is checked in full)."""
        prev = self.neighbours.get(vid)
        stamp = _STAMP.search(payload) if prev is not None else None
        if prev is None or stamp is None:
            return False
        try:
            return 0.0 <= float(stamp[1]) - prev.t_s < NEAR_MIN_INTERVAL_S
        except ValueError:
            return False

    def _deliver(self, topic: str, payload: bytes | bytearray) -> None:
        self._on_message(topic, payload)

    def _load(self, topic: str, key_id: str, payload: bytes, kind: str) -> dict[str, Any]:
        if self._auth is None:
            return codec.load(payload, kind)
        return self._auth.verifier.open(topic, key_id, payload, kind)

    def _on_message(self, topic: str, payload: object) -> None:
        self.counters["received"] += 1
        parsed = self._topics.parse(topic)
        if parsed is None or not isinstance(payload, bytes | bytearray):
            self.counters["unexpected"] += 1
            return
        vid, kind = parsed
        if kind != "cmd" and self._vehicles is not None and vid not in self._vehicles:
            self.counters["unexpected"] += 1  # not a vehicle of this mission
            return
        try:
            if kind == "state":
                self._on_state(topic, vid, bytes(payload))
            elif kind == "status":
                if not payload:
                    self.statuses.pop(vid, None)  # retained value cleared
                    return
                su = codec.status_from(self._load(topic, vid, bytes(payload), "status"))
                if su.vehicle_id != vid:
                    raise MalformedMessage(f"status of {su.vehicle_id!r} on {topic}",
                                           reason="wrong_topic")  # fmt: skip
                before = self.statuses.get(vid)
                if not su.online and before is not None and before.detail.startswith("exited"):
                    return  # a last-will racing a clean exit (some brokers send both)
                self.statuses[vid] = su
            else:
                obj = self._load(topic, OPERATOR, bytes(payload), "cmd")
                cmd = codec.command_from(obj)
                if self._auth is not None and cmd.sender != OPERATOR:
                    raise MalformedMessage(f"command from {cmd.sender!r}", reason="wrong_topic")
                self._commands.append(cmd)
        except MalformedMessage as exc:
            self.counters["malformed"] += 1
            self.counters[f"dropped_{exc.reason}"] = (
                self.counters.get(f"dropped_{exc.reason}", 0) + 1
            )
            log.debug("%s: dropped message on %s (%s): %s", self._id, topic, exc.reason, exc)

    def _on_state(self, topic: str, vid: str, payload: bytes) -> None:
        if vid not in self._sources:
            if vid not in self.near:
                self.counters["unexpected"] += 1  # e.g. our own state, or a far vehicle's
                return
            if self._thinned(vid, payload):
                self.counters["thinned"] += 1
                return
        st = codec.state_from(self._load(topic, vid, payload, "state"))
        if st.vehicle_id != vid:
            raise MalformedMessage(f"state of {st.vehicle_id!r} on {topic}", reason="wrong_topic")
        if self._on_stamp is not None:
            self._on_stamp(vid, st.t_s)  # the clock offset is measured on every authentic state
        limit = self._future_limit(vid) if self._future_limit is not None else None
        if limit is not None and st.t_s > limit:
            raise MalformedMessage(
                f"{vid}'s state stamped {st.t_s - limit:.1f} s past what its clock offset allows",
                reason="future",
            )
        prev = self.neighbours.get(vid)
        if prev is not None and st.t_s <= prev.t_s:
            self.counters["out_of_order"] += 1
            return
        self.neighbours[vid] = st
        self._state_in.set()
