"""MAVLink 2 signing between the companion's link and the emulator, over real UDP sockets:
once signing is set up (--signing-key, or SETUP_SIGNING from the companion) a stranger's
NAV_LAND, unsigned or signed with another key, is refused and counted; the signed companion
link works; a link with the wrong key never locks on."""

from __future__ import annotations

import asyncio
import re
import sys
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.errors import WaitTimeout
from companion.mavlink.link import MavlinkLink
from companion.mavlink.signing import enable_signing, load_key, write_new_key
from companion.mavlink.url import parse_link_url
from tests.support import TIMEOUT_SCALE, free_udp_port_range, wait_until


@asynccontextmanager
async def emulator(*extra: str) -> AsyncIterator[tuple[int, int, list[str]]]:
    """(companion port, emulator port, stderr lines after exit) of a one-vehicle PX4 emulator."""
    base = free_udp_port_range(1)
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "sim_bridge", "--vehicles", "1", "--base-port", str(base),
        "--speedup", "5", "--boot-s", "60", "--ekf-origin-s", "2", *extra,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
    )  # fmt: skip
    assert proc.stdout is not None and proc.stderr is not None
    emu_port = 0
    errors: list[str] = []
    try:
        async with asyncio.timeout(30):
            while (line := (await proc.stdout.readline()).decode().strip()) != "READY":
                if m := re.search(r"from 127\.0\.0\.1:(\d+)", line):
                    emu_port = int(m.group(1))
        yield base, emu_port, errors
    finally:
        proc.terminate()
        _, err = await proc.communicate()
        errors += err.decode().splitlines()


class Stranger(asyncio.DatagramProtocol):
    """Another program on the network: sends COMMAND_LONGs to the vehicle, records the ACKs."""

    def __init__(self, key: bytes | None = None) -> None:
        self.mav = mavlink.MAVLink(None, 255, 190)
        self.mav.robust_parsing = True
        if key is not None:
            enable_signing(self.mav, key, link_id=7, unix_s=time.time())
        self.acks: list[int] = []
        self.signed_rx = 0
        self.transport: Any = None

    def connection_made(self, transport: Any) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr: Any) -> None:
        for msg in self.mav.parse_buffer(data) or []:
            self.signed_rx += bool(msg.get_signed())
            if msg.get_type() == "COMMAND_ACK":
                self.acks.append(msg.command)

    def command(self, command: int, *params: float) -> None:
        p = [*params, *[0.0] * (7 - len(params))]
        msg = self.mav.command_long_encode(1, 1, command, 0, *p)
        self.transport.sendto(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256


@asynccontextmanager
async def stranger(port: int, key: bytes | None = None) -> AsyncIterator[Stranger]:
    loop = asyncio.get_running_loop()
    tr, proto = await loop.create_datagram_endpoint(
        lambda: Stranger(key), local_addr=("127.0.0.1", 0), remote_addr=("127.0.0.1", port)
    )
    try:
        yield proto
    finally:
        tr.close()


def _key(tmp_path: Path, name: str) -> tuple[Path, bytes]:
    path = tmp_path / name
    write_new_key(path)
    return path, load_key(path)


async def _strangers_refused(emu_port: int, key: bytes, wrong: bytes) -> None:
    """An unsigned and a wrongly signed NAV_LAND get nothing; the same socket's next command,
    signed with the key, is acknowledged (so the two were received, in order, and refused)."""
    async with stranger(emu_port) as anon, stranger(emu_port, wrong) as forger:
        anon.command(mavlink.MAV_CMD_NAV_LAND)
        forger.command(mavlink.MAV_CMD_NAV_LAND)
    async with stranger(emu_port, key) as friend:
        friend.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION)
        await wait_until(lambda: bool(friend.acks), 10.0, "the signed command's ACK")
        assert friend.acks == [mavlink.MAV_CMD_REQUEST_MESSAGE] and friend.signed_rx > 0
    assert anon.acks == [] and forger.acks == []


async def test_a_provisioned_emulator_refuses_strangers_and_flies_with_the_key(
    tmp_path: Path,
) -> None:
    path, key = _key(tmp_path, "k")
    _, wrong = _key(tmp_path, "wrong")
    async with (
        emulator("--signing-key", str(path)) as (port, emu_port, errors),
        MavlinkLink(parse_link_url(f"udpin://127.0.0.1:{port}"), name="t", signing_key=key) as link,
    ):
        await link.wait_connected(
            20.0 * TIMEOUT_SCALE
        )  # HEARTBEAT, SET_MESSAGE_INTERVAL ACKs: all signed
        k1 = await link.next_kinematics(5.0 * TIMEOUT_SCALE)
        k2 = await link.next_kinematics(5.0 * TIMEOUT_SCALE)
        assert k2.time_boot_s > k1.time_boot_s
        await _strangers_refused(emu_port, key, wrong)
        assert link.counters()["signature_rejected"] == 0
    summary = [line for line in errors if "signature_rejected=" in line]
    assert summary and "signature_rejected=2" in summary[-1]


async def test_a_link_with_the_wrong_key_never_locks_on(tmp_path: Path) -> None:
    path, _ = _key(tmp_path, "k")
    _, wrong = _key(tmp_path, "wrong")
    async with (
        emulator("--signing-key", str(path)) as (port, _emu, _),
        MavlinkLink(
            parse_link_url(f"udpin://127.0.0.1:{port}"), name="t", signing_key=wrong
        ) as link,
    ):
        with pytest.raises(WaitTimeout, match="no autopilot HEARTBEAT"):
            await link.wait_connected(3.0)
        assert link.counters()["bad_signature"] > 0


async def test_the_companion_provisions_the_emulator_over_setup_signing(tmp_path: Path) -> None:
    _, key = _key(tmp_path, "k")
    _, wrong = _key(tmp_path, "wrong")
    async with (
        emulator() as (port, emu_port, errors),
        MavlinkLink(
            parse_link_url(f"udpin://127.0.0.1:{port}"), name="t", provision_signing_key=key
        ) as link,
    ):
        await link.wait_connected(
            20.0 * TIMEOUT_SCALE
        )  # the streams are requested after SETUP_SIGNING
        await link.next_kinematics(5.0 * TIMEOUT_SCALE)
        await _strangers_refused(emu_port, key, wrong)
        # the link refused the few unsigned frames still in flight when it started verifying;
        # from then on the emulator signs everything
        before = link.counters()["signature_rejected"]
        for _ in range(5):
            await link.next_kinematics(5.0 * TIMEOUT_SCALE)
        assert link.counters()["signature_rejected"] == before
    assert any("SETUP_SIGNING" in line and "applied" in line for line in errors)


def test_signing_keys_per_vehicle_and_for_the_rest(tmp_path: Path) -> None:
    from sim_bridge.config import from_args, parser

    (a, b) = (tmp_path / "a.key", tmp_path / "b.key")
    write_new_key(a)
    write_new_key(b)
    cfg = from_args(parser().parse_args(
        ["--vehicles", "3", "--signing-key", f"v1={a}", "--signing-key", str(b)]
    ))  # fmt: skip
    assert cfg.vehicle_signing_keys == (None, load_key(a), None)
    assert cfg.signing_key == load_key(b)  # v0 and v2


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--signing-key", "v7={a}"], "--signing-key v7={a}: no vehicle 'v7' (vehicles: v0, v1)"),
        (["--signing-key", "v1={a}", "--signing-key", "v1={a}"], "vehicle v1 has a key already"),
        (["--signing-key", "{a}", "--signing-key", "{a}"], "one key for every vehicle was given"),
        (["--signing-key", "v0={a}.missing"], "--signing-key {a}.missing: cannot read"),
    ],
)
def test_bad_signing_keys_are_one_line(tmp_path: Path, args: list[str], needle: str) -> None:
    from sim_bridge.config import from_args, parser
    from sim_bridge.errors import ConfigError

    a = tmp_path / "a.key"
    write_new_key(a)
    with pytest.raises(ConfigError) as exc:
        from_args(parser().parse_args(["--vehicles", "2", *(x.format(a=a) for x in args)]))
    assert needle.format(a=a) in str(exc.value) and "\n" not in str(exc.value)
