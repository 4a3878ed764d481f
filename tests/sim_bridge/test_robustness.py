"""Garbage, truncated frames, unknown messages, foreign sysids, bursts; clients that leave and return."""

from __future__ import annotations

import random
import re
import socket

from tests.sim_bridge.mavclient import command, connect, emulator, mavutil, recv

M = mavutil.mavlink


def _frame(msg: object, mav: object) -> bytes:
    return bytes(msg.pack(mav))  # type: ignore[attr-defined]


def _summary(stderr: str, key: str) -> int:
    m = re.search(rf"\b{key}=(\d+)", stderr)
    assert m is not None, f"no {key} in the emulator's summary: {stderr[-1500:]}"
    return int(m.group(1))


def test_garbage_is_counted_and_dropped() -> None:
    with emulator("--speedup", "5", "--boot-s", "1") as emu:
        c = connect(emu, sysid=200, compid=190)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            # Where the vehicle sends from: its own socket, printed at start.
            vport = int(re.search(r"from 127\.0\.0\.1:(\d+)", emu.lines[0]).group(1))  # type: ignore[union-attr]
            dest = ("127.0.0.1", vport)
            rng = random.Random(7)
            enc = mavutil.mavlink.MAVLink(None, srcSystem=200, srcComponent=190)
            good = _frame(
                enc.command_long_encode(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0),
                enc,
            )
            for _ in range(300):  # random bytes, some starting with a MAVLink magic byte
                junk = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
                sock.sendto(rng.choice([b"", b"\xfd", b"\xfe"]) + junk, dest)
            sock.sendto(good[: len(good) // 2], dest)  # truncated frame
            bad_crc = bytearray(good)
            bad_crc[-1] ^= 0xFF
            sock.sendto(bytes(bad_crc), dest)
            # A well-formed MAVLink 2 frame of a message id nobody knows.
            sock.sendto(
                bytes([0xFD, 4, 0, 0, 9, 200, 190, 0x39, 0x30, 0x00, 1, 2, 3, 4, 0x12, 0x34]), dest
            )
            # Commands for another system: never acked.
            other = enc.command_long_encode(
                9, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
            )
            for _ in range(20):
                sock.sendto(_frame(other, enc), dest)
            # A burst of valid frames glued together in datagrams.
            hb = _frame(enc.heartbeat_encode(6, 8, 0, 0, 4), enc)
            for _ in range(200):
                sock.sendto(hb * 10, dest)
        finally:
            sock.close()
        # Still alive and answering, with correct addressing. (The kernel may have dropped
        # datagrams of the burst, ours too: retry like any MAVLink client does.)
        ack = command(
            c, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, timeout=1, attempts=3
        )
        assert (ack.result, ack.target_system) == (0, 200)
        recv(c, "AUTOPILOT_VERSION", 3)
        hb = recv(c, "HEARTBEAT", 3)
        assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED  # the foreign ARM was not obeyed
        recv(c, "LOCAL_POSITION_NED", 3)
    assert _summary(emu.stderr, "bad") > 100
    assert _summary(emu.stderr, "other_sysid") >= 10  # (the kernel may drop some of them)


def test_client_that_leaves_and_returns_is_served_again() -> None:
    with emulator("--speedup", "2", "--boot-s", "1") as emu:
        c = connect(emu)
        assert command(c, M.MAV_CMD_GET_MESSAGE_INTERVAL, 32).result == 0
        # A client that talks first from its own port (udpout style) is answered there too.
        vport = int(re.search(r"from 127\.0\.0\.1:(\d+)", emu.lines[0]).group(1))  # type: ignore[union-attr]
        out = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{vport}",
            source_system=201,
            source_component=190,
            dialect="ardupilotmega",
        )
        emu.conns.append(out)
        out.mav.heartbeat_send(6, 8, 0, 0, 4)
        ack = command(out, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        assert ack.target_system == 201
        # The base-port client goes away; the vehicle keeps sending there (the ICMP errors are
        # counted, not fatal) and keeps serving the other client for a few heartbeats.
        c.close()
        emu.conns.remove(c)
        for _ in range(3):
            out.mav.heartbeat_send(6, 8, 0, 0, 4)
            recv(out, "HEARTBEAT", 3)
        # A new client on the base port is served again.
        c2 = connect(emu)
        assert command(c2, M.MAV_CMD_GET_MESSAGE_INTERVAL, 32).result == 0
        out.close()
        emu.conns.remove(out)
        recv(c2, "LOCAL_POSITION_NED", 3)
        assert command(c2, M.MAV_CMD_GET_MESSAGE_INTERVAL, 32).result == 0
