"""Telemetry logs (.tlog) and GCS forwarding: packets split right, files pymavlink reads."""

from __future__ import annotations

import asyncio
import socket
import subprocess
import sys
from pathlib import Path

from pymavlink import mavutil

from companion.mavlink import tlog
from companion.mavlink.codec import MavCodec
from companion.mavlink.transport import open_transport
from companion.mavlink.url import parse_link_url
from tests.support import free_udp_port_range, wait_until


def packets() -> list[bytes]:
    ap = MavCodec(3, 1)
    return [
        ap.encode(ap.mav.heartbeat_encode(2, 12, 0, 0, 3)),
        ap.encode(ap.mav.local_position_ned_encode(1000, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3)),
        ap.encode(ap.mav.statustext_encode(6, b"ready to fly")),
    ]


def test_the_splitter_returns_whole_packets_whatever_the_chunks() -> None:
    ps = packets()
    stream = b"\x00garbage" + ps[0] + ps[1] + b"\x17" + ps[2]
    for size in (1, 3, 7, 64, len(stream)):
        sp = tlog.PacketSplitter()
        out: list[bytes] = []
        for k in range(0, len(stream), size):
            out += sp.feed(stream[k : k + size])
        assert out == ps, size


def test_a_signed_mavlink2_packet_keeps_its_signature() -> None:
    p = bytearray(packets()[0])
    p[2] |= tlog.SIGNED
    signed = bytes(p) + bytes(range(13))
    assert tlog.PacketSplitter().feed(signed + packets()[1]) == [signed, packets()[1]]


async def test_a_tapped_link_writes_a_tlog_pymavlink_reads_and_feeds_the_gcs(
    tmp_path: Path,
) -> None:
    path = tmp_path / "mavlink.tlog"
    port, gcs_port = free_udp_port_range(1), free_udp_port_range(1)
    got: list[bytes] = []
    heard: list[bytes] = []
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", gcs_port))
    gcs.setblocking(False)
    loop = asyncio.get_running_loop()
    loop.add_reader(gcs.fileno(), lambda: heard.append(gcs.recv(4096)))
    autopilot = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    autopilot.bind(("127.0.0.1", 0))
    us = MavCodec(255, 190)
    command = us.encode(us.mav.command_long_encode(3, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    try:
        with tlog.recording(path, ("127.0.0.1", gcs_port)) as tap:
            url = parse_link_url(f"udpin://127.0.0.1:{port}")
            async with open_transport(url, lambda data, src: got.append(data)) as tr:
                ps = packets()
                autopilot.sendto(ps[0] + ps[1], ("127.0.0.1", port))  # two in one datagram
                autopilot.sendto(ps[2], ("127.0.0.1", port))
                await wait_until(lambda: len(got) == 2, 5.0, "both datagrams")
                tr.accept_peer(autopilot.getsockname())
                tr.send(command)
                await wait_until(lambda: len(heard) == 3, 5.0, "the GCS got every packet")
            assert tap is not None and tap.packets["rx"] == 3 and tap.packets["tx"] == 1
    finally:
        loop.remove_reader(gcs.fileno())
        gcs.close()
        autopilot.close()
    assert heard == packets(), "forwarded one packet per datagram, unchanged"
    log = mavutil.mavlink_connection(str(path))
    types = []
    while (m := log.recv_match()) is not None:
        types.append((m.get_type(), m.get_srcSystem()))
        assert abs(m._timestamp - log.timestamp) < 1.0  # every record is stamped
    log.close()
    assert types == [("HEARTBEAT", 3), ("LOCAL_POSITION_NED", 3), ("STATUSTEXT", 3),
                     ("COMMAND_LONG", 255)]  # fmt: skip


def test_mavlogdump_reads_what_a_tap_writes(tmp_path: Path) -> None:
    path = tmp_path / "x.tlog"
    with path.open("wb") as f:
        tap = tlog.Tap(f, clock=lambda: 1_700_000_000.25)
        for p in packets():
            tap.received(p[:5])  # as a serial port would deliver it
            tap.received(p[5:])
    dump = subprocess.run(
        [sys.executable, "-m", "pymavlink.tools.mavlogdump", "--types", "STATUSTEXT", str(path)],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert dump.returncode == 0, dump.stderr
    assert "ready to fly" in dump.stdout and "2023-11-14" in dump.stdout  # the stamped time
