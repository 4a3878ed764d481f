"""`iapf monitor`'s keys on a real broker: signed with the operator key when it is given,
refused in one line when the swarm is signed and it is not.

The monitor runs on a pseudo-terminal (its keys work only on a terminal, like an operator's);
a "vehicle" publishes signed statuses, and a listener on the command topic checks what the
keys sent against the swarm's public keys.
"""

from __future__ import annotations

import asyncio
import fcntl
import os
import pty
import struct
import sys
import termios
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path

import aiomqtt
import pytest

from companion.errors import MalformedMessage
from companion.fly.supervisor import UNSIGNED_REFUSED
from companion.security.config import SecurityOptions, bus_auth, listener_auth
from companion.security.keys import OPERATOR, SWARM_KEYS, generate
from companion.swarm import codec
from companion.swarm.topics import Topics
from tests.companion.conftest import Mosquitto

ROOT = Path(__file__).resolve().parents[2]
DEMO = ROOT / "missions" / "demo.yaml"
IDS = ("L", "F1", "F2")
T = Topics("demo")


class Bus:
    """The vehicles' side: L's signed status; every command payload heard."""

    def __init__(self, port: int, keys: Path) -> None:
        self.port = port
        self.commands: list[bytes] = []
        auth = bus_auth(SecurityOptions(keys / "L.key", keys / SWARM_KEYS), "L", IDS)
        assert auth is not None and auth.signer is not None
        self.signer = auth.signer

    async def run(self) -> None:
        async with aiomqtt.Client("127.0.0.1", self.port) as c, asyncio.TaskGroup() as tg:
            await c.subscribe(T.cmd, qos=1)
            tg.create_task(self._status(c))
            async for m in c.messages:
                if isinstance(m.payload, bytes):
                    self.commands.append(m.payload)

    async def _status(self, c: aiomqtt.Client) -> None:
        """L's status, signed, five times a second (not retained: nothing outlives the test)."""
        for k in range(10_000):
            status = codec.status_body(codec.StatusMsg("L", True, "hover", 0.2 * k))
            await c.publish(T.status("L"), self.signer.seal(T.status("L"), status), qos=1)
            await asyncio.sleep(0.2)


@asynccontextmanager
async def monitor(port: int, out: Path, *extra: str) -> AsyncIterator[tuple[int, list[bytes]]]:
    """`iapf monitor` on a pseudo-terminal: (the terminal's master fd, its stderr lines)."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 200, 0, 0))
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "companion", "monitor", "--broker", f"mqtt://127.0.0.1:{port}",
        "--mission", str(DEMO), "--out", str(out), "--timeout", "120", *extra,
        stdin=slave, stdout=slave, stderr=asyncio.subprocess.PIPE, cwd=ROOT,
        env={**os.environ, "TERM": "xterm"},
    )  # fmt: skip
    os.close(slave)
    errors: list[bytes] = []

    async def read_errors() -> None:
        assert proc.stderr is not None
        while line := await proc.stderr.readline():
            errors.append(line)

    def drain_terminal() -> None:  # the live view's output: read so the child never blocks
        try:
            os.read(master, 65536)
        except OSError:
            asyncio.get_running_loop().remove_reader(master)

    asyncio.get_running_loop().add_reader(master, drain_terminal)
    try:
        async with asyncio.TaskGroup() as tg:
            reader = tg.create_task(read_errors())
            yield master, errors
            proc.terminate()
            await proc.wait()
            await reader
    finally:
        asyncio.get_running_loop().remove_reader(master)
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
        os.close(master)


async def press_until(tty: int, key: bytes, done: Callable[[], bool], what: str) -> None:
    """Press ``key`` on the terminal every half second (the monitor must be on the broker and
    have heard the swarm first) until ``done``; fail naming ``what`` after 60 s."""
    for _ in range(120):
        os.write(tty, key)
        await asyncio.sleep(0.5)
        if done():
            return
    raise AssertionError(f"timed out after 60 s waiting for {what}")


@pytest.mark.timeout(120)
async def test_monitor_keys_send_commands_signed_with_the_operator_key(
    tmp_path: Path, mosquitto: Mosquitto
) -> None:
    keys = tmp_path / "keys"
    generate(IDS, keys, mission="demo")
    bus = Bus(mosquitto.port, keys)
    verifier = listener_auth(keys / SWARM_KEYS).verifier
    async with asyncio.TaskGroup() as tg:
        listener = tg.create_task(bus.run())
        async with monitor(mosquitto.port, tmp_path / "mon", "--keys", str(keys)) as (tty, _):
            await press_until(tty, b"l", lambda: bool(bus.commands), "a land command")
        listener.cancel()
    cmd = codec.command_from(verifier.open(T.cmd, OPERATOR, bus.commands[0], "cmd"))
    assert cmd.command == "land" and cmd.sender == OPERATOR
    with pytest.raises(MalformedMessage):  # and it is the operator's signature, not another's
        listener_auth(keys / SWARM_KEYS).verifier.open(T.cmd, "L", bus.commands[0], "cmd")


@pytest.mark.parametrize("given", ["nothing", "swarm keys"])
@pytest.mark.timeout(120)
async def test_monitor_keys_refuse_a_signed_swarm_without_the_operator_key(
    tmp_path: Path, mosquitto: Mosquitto, given: str
) -> None:
    keys = tmp_path / "keys"
    generate(IDS, keys, mission="demo")
    bus = Bus(mosquitto.port, keys)
    extra = ["--swarm-keys", str(keys / SWARM_KEYS)] if given == "swarm keys" else []
    async with asyncio.TaskGroup() as tg:
        listener = tg.create_task(bus.run())
        async with monitor(mosquitto.port, tmp_path / "mon", *extra) as (tty, errors):

            def refused() -> bool:
                return any(UNSIGNED_REFUSED.encode() in line for line in errors)

            await press_until(tty, b"l", refused, "the monitor refusing the land key")
        listener.cancel()
    assert bus.commands == [], "nothing was sent"
    line = next(x for x in errors if UNSIGNED_REFUSED.encode() in x).decode().strip()
    assert line.endswith(f"[l] land NOT sent: {UNSIGNED_REFUSED}"), line


def test_monitor_operator_key_checked_against_the_swarm_keys(tmp_path: Path) -> None:
    import subprocess

    keys = tmp_path / "keys"
    generate(IDS, keys, mission="demo")
    r = subprocess.run(
        [sys.executable, "-m", "companion", "monitor", "--broker", "mqtt://127.0.0.1:1",
         "--mission", str(DEMO), "--operator-key", str(keys / "F1.key"),
         "--swarm-keys", str(keys / SWARM_KEYS), "--out", str(tmp_path / "mon")],
        capture_output=True, text=True, cwd=ROOT, timeout=60,
    )  # fmt: skip
    assert r.returncode == 2
    assert r.stderr.strip() == (
        f"iapf monitor: {keys / 'F1.key'}: not operator's key (its public key is not the one "
        f"{keys / SWARM_KEYS} lists for operator)"
    )
