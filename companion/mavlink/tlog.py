"""MAVLink traffic recorded as a telemetry log (.tlog, as MAVProxy writes it) and forwarded
to a ground station.

A .tlog is a sequence of records: an 8-byte big-endian timestamp (UNIX microseconds) and one
raw MAVLink packet; pymavlink's ``mavutil.mavlink_connection("x.tlog")``, ``mavlogdump.py``,
MAVExplorer and MAVProxy read it. Both directions are recorded (the autopilot's telemetry
and the companion's commands and setpoints), each split into whole packets
(``PacketSplitter``). With a GCS address, every packet from the autopilot is also sent there
(UDP), so QGroundControl or MAVProxy listening there sees the fleet live, one sysid per
vehicle.

The transport (companion.mavlink.transport) taps its bytes when a ``recording`` is active in
the current context, so no link has to know about it.
"""

from __future__ import annotations

import contextlib
import contextvars
import logging
import socket
import struct
import time
from collections.abc import AsyncIterator, Callable, Iterator
from pathlib import Path
from typing import IO, TYPE_CHECKING

from companion.errors import UsageError

if TYPE_CHECKING:
    from companion.mavlink.transport import OnData, Transport

log = logging.getLogger(__name__)

MAGIC_V1, MAGIC_V2 = 0xFE, 0xFD
SIGNED = 0x01  # MAVLink 2 incompat flag: a 13-byte signature follows the checksum
_STAMP = struct.Struct(">Q")


class PacketSplitter:
    """Bytes in (datagrams, stream chunks), whole MAVLink 1/2 packets out; pure, no I/O.

    Bytes before a start marker are skipped; a packet cut across chunks waits for the rest.
    """

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[bytes]:
        buf = self._buf
        buf += data
        out: list[bytes] = []
        while buf:
            if buf[0] not in (MAGIC_V1, MAGIC_V2):
                start = next((k for k, b in enumerate(buf) if b in (MAGIC_V1, MAGIC_V2)), len(buf))
                del buf[:start]
                continue
            if len(buf) < 3:
                break
            n = buf[1]
            total = n + 8 if buf[0] == MAGIC_V1 else n + 12 + (13 if buf[2] & SIGNED else 0)
            if len(buf) < total:
                break
            out.append(bytes(buf[:total]))
            del buf[:total]
        return out


class Tap:
    """Records both directions of one link into ``file`` and forwards the autopilot's
    packets to ``gcs`` (host, port), if given."""

    def __init__(
        self,
        file: IO[bytes] | None,
        gcs: tuple[str, int] | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self._file = file
        self._rx, self._tx = PacketSplitter(), PacketSplitter()
        self._clock = clock
        self._gcs = gcs
        self._sock: socket.socket | None = None
        if gcs is not None:
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._sock.setblocking(False)
        self.packets = {"rx": 0, "tx": 0, "gcs_dropped": 0}

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()

    def _record(self, packets: list[bytes], direction: str) -> None:
        self.packets[direction] += len(packets)
        if self._file is not None:
            stamp = _STAMP.pack(int(self._clock() * 1e6))
            self._file.write(b"".join(stamp + p for p in packets))

    def received(self, data: bytes) -> None:
        packets = self._rx.feed(data)
        self._record(packets, "rx")
        if self._sock is not None and self._gcs is not None:
            for p in packets:
                try:
                    self._sock.sendto(p, self._gcs)
                except (BlockingIOError, OSError):  # a GCS that is not there yet
                    self.packets["gcs_dropped"] += 1

    def sent(self, data: bytes) -> None:
        self._record(self._tx.feed(data), "tx")

    def rx(self, on_data: OnData) -> OnData:
        """``on_data`` with every received byte recorded first."""

        def tapped(data: bytes, source: object) -> None:
            self.received(data)
            on_data(data, source)

        return tapped

    def tx(self, transport: Transport) -> Transport:
        """``transport`` with every sent byte recorded."""
        return _TappedTransport(transport, self)


class _TappedTransport:
    def __init__(self, inner: Transport, tap: Tap) -> None:
        self._inner = inner
        self._tap = tap

    def send(self, data: bytes) -> None:
        self._tap.sent(data)
        self._inner.send(data)

    def accept_peer(self, source: object) -> None:
        self._inner.accept_peer(source)

    @property
    def peer(self) -> str:
        return self._inner.peer

    @property
    def fixed_remote(self) -> tuple[str, int] | None:
        return self._inner.fixed_remote


def gcs_address(text: str | None) -> tuple[str, int] | None:
    """--gcs udpout://HOST:PORT (or pymavlink's udpout:HOST:PORT) -> (host, port)."""
    if text is None:
        return None
    from companion.mavlink.url import parse_link_url

    url = parse_link_url(text)
    if url.scheme != "udpout":
        raise UsageError(f"--gcs {text}: expected udpout://HOST:PORT (the ground station)")
    return url.host, url.port


_CURRENT: contextvars.ContextVar[Tap | None] = contextvars.ContextVar("iapf_tlog", default=None)


def current() -> Tap | None:
    """The recording active in this context (transports opened now are tapped), or None."""
    return _CURRENT.get()


@contextlib.contextmanager
def recording(path: Path | None, gcs: tuple[str, int] | None = None) -> Iterator[Tap | None]:
    """Record the links opened inside into ``path`` (a .tlog) and forward to ``gcs``; with
    neither, nothing is tapped."""
    if path is None and gcs is None:
        yield None
        return
    with contextlib.ExitStack() as stack:
        file = stack.enter_context(path.open("wb")) if path is not None else None
        tap = Tap(file, gcs)
        stack.callback(tap.close)
        token = _CURRENT.set(tap)
        try:
            yield tap
        finally:
            _CURRENT.reset(token)
            log.info("tlog %s: %s", path, tap.packets)


@contextlib.asynccontextmanager
async def arecording(path: Path | None, gcs: tuple[str, int] | None = None) -> AsyncIterator[None]:
    """``recording`` for an ``async with`` beside the link it taps (same task, same context)."""
    with recording(path, gcs):
        yield
