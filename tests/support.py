"""Helpers shared by the test suites: condition waits and free loopback ports."""

from __future__ import annotations

import asyncio
import contextlib
import os
import shutil
import sys
import time
from collections.abc import AsyncIterator, Awaitable, Callable

from companion.fly.supervisor import free_tcp_port, free_udp_base

__all__ = ["free_tcp_port", "free_udp_port_range", "one_emulator", "wait_until"]


#: Every wait's bound is a safety net, not a verdict: lockstep runs slow down on a busy machine
#: instead of changing their outcome, so the nets are stretched (IAPF_TEST_TIMEOUT_SCALE).
TIMEOUT_SCALE = float(os.environ.get("IAPF_TEST_TIMEOUT_SCALE", "4"))


async def wait_until(
    predicate: Callable[[], bool | Awaitable[bool]], timeout_s: float, what: str = "condition"
) -> None:
    """Poll ``predicate`` until it is true; fail the test naming ``what`` after
    ``timeout_s`` x ``TIMEOUT_SCALE`` wall seconds."""
    timeout_s *= TIMEOUT_SCALE
    deadline = time.monotonic() + timeout_s
    while True:
        result = predicate()
        if not isinstance(result, bool):
            result = await result
        if result:
            return
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.02)


def free_udp_port_range(count: int) -> int:
    """A base port such that base..base+count-1 are all free UDP ports on 127.0.0.1."""
    return free_udp_base(count)


# Debian and Ubuntu install the broker in /usr/sbin, which is not on a normal user's PATH.
MOSQUITTO_DIRS = ("/usr/sbin", "/usr/local/sbin", "/opt/homebrew/sbin")


def mosquitto_binary() -> str | None:
    """The mosquitto executable: on PATH, else where distributions put it; None when absent."""
    return shutil.which("mosquitto") or shutil.which(
        "mosquitto", path=os.pathsep.join(MOSQUITTO_DIRS)
    )


@contextlib.asynccontextmanager
async def one_emulator(*args: str) -> AsyncIterator[int]:
    """``python -m sim_bridge --vehicles 1`` with ``args`` on a free port, once it says READY:
    yields its MAVLink port; terminated on exit."""
    base = free_udp_port_range(1)
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "sim_bridge", "--vehicles", "1", "--base-port", str(base), *args,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.DEVNULL,
    )  # fmt: skip
    assert proc.stdout is not None
    try:
        async with asyncio.timeout(30):
            while (await proc.stdout.readline()).strip() != b"READY":
                pass
        yield base
    finally:
        if proc.returncode is None:
            proc.terminate()
        await proc.wait()
