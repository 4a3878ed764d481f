"""Asyncio byte transports for a vehicle link: UDP in/out, TCP out, serial; no threads."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import socket
import termios
import tty
from collections.abc import AsyncIterator, Callable
from typing import Protocol, cast

from companion.errors import PeerError, UsageError
from companion.mavlink import tlog
from companion.mavlink.url import LinkUrl

log = logging.getLogger(__name__)

OnData = Callable[[bytes, object], None]  # (bytes, source address or None)
OnLost = Callable[[str], None]  # why the transport is gone (TCP closed, serial device failed)


class Transport(Protocol):
    """Where a link writes bytes; received bytes go to the ``on_data`` callback it was given."""

    def send(self, data: bytes) -> None: ...

    def accept_peer(self, source: object) -> None:
        """Reply to ``source`` from now on (udpin: once the link has validated its traffic)."""
        ...

    @property
    def peer(self) -> str: ...

    @property
    def fixed_remote(self) -> tuple[str, int] | None:
        """The address given in the URL (udpout, resolved), None where the peer is learned."""
        ...


class _Datagram(asyncio.DatagramProtocol):
    def __init__(self, on_data: OnData) -> None:
        self._on_data = on_data
        self.transport: asyncio.DatagramTransport | None = None
        self.remote: tuple[str, int] | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.DatagramTransport, transport)

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self._on_data(data, addr)

    def error_received(self, exc: Exception) -> None:
        log.debug("udp error: %s", exc)  # ICMP port unreachable while the peer is down


class UdpTransport:
    """udpin: bind and answer the validated autopilot's address; udpout: a fixed address.

    On udpin the reply address is only taken from datagrams the link has decoded as coming
    from its autopilot, so garbage from another port cannot hijack the link.
    """

    def __init__(self, proto: _Datagram, fixed_remote: tuple[str, int] | None) -> None:
        self._proto = proto
        self._fixed = fixed_remote

    @property
    def fixed_remote(self) -> tuple[str, int] | None:
        return self._fixed

    def accept_peer(self, source: object) -> None:
        if self._fixed is None and isinstance(source, tuple):
            self._proto.remote = (str(source[0]), int(source[1]))

    def send(self, data: bytes) -> None:
        remote = self._fixed or self._proto.remote
        if remote is None or self._proto.transport is None:
            return  # nobody has talked to us yet
        self._proto.transport.sendto(data, remote)

    @property
    def peer(self) -> str:
        remote = self._fixed or self._proto.remote
        return f"udp://{remote[0]}:{remote[1]}" if remote else "udp://(no peer yet)"


class StreamTransport:
    """A TCP stream to a MAVLink server."""

    def __init__(self, writer: asyncio.StreamWriter, name: str) -> None:
        self._writer = writer
        self._name = name

    fixed_remote = None

    def accept_peer(self, source: object) -> None:
        pass

    def send(self, data: bytes) -> None:
        if not self._writer.is_closing():
            self._writer.write(data)

    @property
    def peer(self) -> str:
        return self._name


class SerialTransport:
    """A tty opened non-blocking, read through the event loop's reader callback."""

    def __init__(self, fd: int, name: str) -> None:
        self._fd = fd
        self._name = name
        self._pending = bytearray()
        self._loop = asyncio.get_running_loop()

    fixed_remote = None

    def accept_peer(self, source: object) -> None:
        pass

    def send(self, data: bytes) -> None:
        if self._pending:
            self._pending += data
            return
        try:
            n = os.write(self._fd, data)
        except BlockingIOError:
            n = 0
        if n < len(data):
            self._pending += data[n:]
            self._loop.add_writer(self._fd, self._flush)

    def _flush(self) -> None:
        try:
            n = os.write(self._fd, bytes(self._pending))
        except BlockingIOError:
            return
        del self._pending[:n]
        if not self._pending:
            self._loop.remove_writer(self._fd)

    @property
    def peer(self) -> str:
        return self._name


_BAUDS = {
    b: getattr(termios, f"B{b}")
    for b in (9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 921600, 1500000)
    if hasattr(termios, f"B{b}")
}


@contextlib.asynccontextmanager
async def open_transport(
    url: LinkUrl, on_data: OnData, on_lost: OnLost | None = None
) -> AsyncIterator[Transport]:
    """Open the transport ``url`` names; bytes received go to ``on_data``. Within a
    ``tlog.recording`` both directions are also recorded (companion.mavlink.tlog).

    With ``on_lost`` a transport that goes away (the TCP server closes, the serial device
    fails) says so there, and the owner decides; without it a closed TCP connection raises
    PeerError out of this context."""
    tap = tlog.current()
    async with _open(url, tap.rx(on_data) if tap else on_data, on_lost) as transport:
        yield tap.tx(transport) if tap else transport


@contextlib.asynccontextmanager
async def _open(url: LinkUrl, on_data: OnData, on_lost: OnLost | None) -> AsyncIterator[Transport]:
    loop = asyncio.get_running_loop()
    if url.scheme in ("udpin", "udpout"):
        proto = _Datagram(on_data)
        if url.scheme == "udpin":
            try:
                dtr, _ = await loop.create_datagram_endpoint(
                    lambda: proto, local_addr=(url.host, url.port)
                )
            except OSError as exc:
                raise UsageError(f"{url}: cannot listen ({exc.strerror})") from exc
            fixed = None
        else:
            try:  # resolved, to compare with datagram sources
                info = await loop.getaddrinfo(
                    url.host, url.port, family=socket.AF_INET, type=socket.SOCK_DGRAM
                )
            except OSError as exc:
                raise UsageError(f"{url}: cannot resolve {url.host} ({exc})") from exc
            fixed = (str(info[0][4][0]), int(info[0][4][1]))
            dtr, _ = await loop.create_datagram_endpoint(lambda: proto, local_addr=("127.0.0.1", 0))
        try:
            yield UdpTransport(proto, fixed)
        finally:
            dtr.close()
    elif url.scheme == "tcpout":
        try:
            reader, writer = await asyncio.wait_for(
                asyncio.open_connection(url.host, url.port), timeout=5.0
            )
        except (OSError, TimeoutError) as exc:
            raise PeerError(f"{url}: cannot connect ({exc})") from exc

        async def pump() -> None:
            try:
                while chunk := await reader.read(65536):
                    on_data(chunk, None)
                why = f"{url}: the server closed the connection"
            except OSError as exc:
                why = f"{url}: {exc}"
            if on_lost is None:
                raise PeerError(why)
            on_lost(why)

        try:
            async with asyncio.TaskGroup() as tg:
                task = tg.create_task(pump())
                try:
                    yield StreamTransport(writer, str(url))
                finally:
                    task.cancel()
                    writer.close()
                    with contextlib.suppress(OSError, TimeoutError):
                        async with asyncio.timeout(1.0):  # closed now, not left to the GC
                            await writer.wait_closed()
        except BaseExceptionGroup as eg:
            if len(eg.exceptions) == 1 and isinstance(eg.exceptions[0], PeerError):
                raise eg.exceptions[0] from None  # the server went away
            raise
    else:
        try:
            fd = os.open(url.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError as exc:
            raise UsageError(f"{url}: cannot open {url.device} ({exc.strerror})") from exc
        try:
            if os.isatty(fd):
                if url.baud not in _BAUDS:
                    raise UsageError(f"{url}: unsupported baud rate {url.baud}")
                tty.setraw(fd)
                attrs = termios.tcgetattr(fd)
                attrs[4] = attrs[5] = _BAUDS[url.baud]
                attrs[2] |= termios.CLOCAL | termios.CREAD
                termios.tcsetattr(fd, termios.TCSANOW, attrs)

            def readable() -> None:
                try:
                    chunk = os.read(fd, 4096)
                except BlockingIOError:
                    return
                except OSError as exc:  # unplugged: EIO
                    loop.remove_reader(fd)
                    if on_lost is None:
                        raise
                    on_lost(f"{url}: {exc.strerror}")
                    return
                if chunk:
                    on_data(chunk, None)

            loop.add_reader(fd, readable)
            try:
                yield SerialTransport(fd, str(url))
            finally:
                loop.remove_reader(fd)
                loop.remove_writer(fd)
        finally:
            os.close(fd)
