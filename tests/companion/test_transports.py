"""serial:// and tcpout:// links to the real emulator through byte relays (a pty, a TCP server),
the way a telemetry radio or mavlink-router sits between a companion and its autopilot."""

from __future__ import annotations

import asyncio
import contextlib
import os
import tty
from collections.abc import Callable

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.mavlink.link import MavlinkLink
from companion.mavlink.url import parse_link_url
from tests.support import TIMEOUT_SCALE, free_tcp_port, one_emulator


def emulator_port() -> contextlib.AbstractAsyncContextManager[int]:
    return one_emulator("--speedup", "5", "--lockstep")


class UdpSide(asyncio.DatagramProtocol):
    """The relay's UDP end: receives the emulator's datagrams, answers its address."""

    def __init__(self, to_serial: Callable[[bytes], None]) -> None:
        self.to_serial = to_serial
        self.peer: tuple[str, int] | None = None
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.peer = addr
        self.to_serial(data)

    def send(self, data: bytes) -> None:
        if self.peer is not None and self.transport is not None:
            self.transport.sendto(data, self.peer)


async def exercise(url: str) -> None:
    async with MavlinkLink(parse_link_url(url), name="t") as link:
        # wall-clock waits, scaled: a boot of 10 simulated s at --speedup 5 takes longer on a
        # busy machine (one CI run with two CPU hogs: no EKF origin within 20 s); the connect
        # includes SET_MESSAGE_INTERVAL commands with ACKs
        await link.wait_connected(20.0 * TIMEOUT_SCALE)
        assert link.flavour.name == "px4" and link.sysid == 1
        k1 = await link.next_kinematics(5.0 * TIMEOUT_SCALE)
        k2 = await link.next_kinematics(5.0 * TIMEOUT_SCALE)
        assert k2.time_boot_s > k1.time_boot_s
        await link.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION)
        await link.set_param("MIS_TAKEOFF_ALT", 12.5)


async def test_serial_link_through_a_pty(tmp_path: object) -> None:
    master, slave = os.openpty()
    tty.setraw(master)
    name = os.ttyname(slave)
    loop = asyncio.get_running_loop()
    async with emulator_port() as port:
        side = UdpSide(lambda b: os.write(master, b))
        tr, _ = await loop.create_datagram_endpoint(lambda: side, local_addr=("127.0.0.1", port))

        def from_serial() -> None:
            with contextlib.suppress(BlockingIOError, OSError):
                side.send(os.read(master, 4096))

        os.set_blocking(master, False)
        loop.add_reader(master, from_serial)
        try:
            await exercise(f"serial://{name}:115200")
        finally:
            loop.remove_reader(master)
            tr.close()
            os.close(master)
            os.close(slave)


async def test_tcpout_link_through_a_tcp_relay() -> None:
    loop = asyncio.get_running_loop()
    tcp_port = free_tcp_port()
    writers: list[asyncio.StreamWriter] = []

    def to_tcp(data: bytes) -> None:
        for w in writers:
            w.write(data)

    async with emulator_port() as port:
        side = UdpSide(to_tcp)
        tr, _ = await loop.create_datagram_endpoint(lambda: side, local_addr=("127.0.0.1", port))

        async def client(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            writers.append(writer)
            while chunk := await reader.read(4096):
                side.send(chunk)

        server = await asyncio.start_server(client, "127.0.0.1", tcp_port)
        try:
            await exercise(f"tcpout://127.0.0.1:{tcp_port}")
        finally:
            for w in writers:
                w.close()
            server.close()
            await server.wait_closed()
            tr.close()


def test_bad_serial_device_is_a_clear_error() -> None:
    from companion.errors import UsageError

    async def go() -> None:
        async with MavlinkLink(parse_link_url("serial:///dev/does-not-exist:57600")):
            pass

    with pytest.raises(UsageError, match="cannot open /dev/does-not-exist"):
        asyncio.run(go())
