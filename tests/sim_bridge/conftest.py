"""Fixtures of the emulator tests: the real `python -m sim_bridge` process on free loopback ports."""

from __future__ import annotations

import asyncio
import os
import signal
import sys
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from dataclasses import dataclass, field

import pytest

# pymavlink clients in these tests speak MAVLink 2, like the companion does.
os.environ.setdefault("MAVLINK20", "1")

from tests.support import free_udp_port_range  # noqa: E402

READY_TIMEOUT_S = 15.0
REPO_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@dataclass
class EmulatorProcess:
    proc: asyncio.subprocess.Process
    base_port: int
    lines: list[str] = field(default_factory=list)
    stderr: bytes = b""


@asynccontextmanager
async def run_emulator(*args: str, vehicles: int = 1) -> AsyncIterator[EmulatorProcess]:
    """Start the emulator with ``args`` (ports chosen here), wait for READY, stop it with SIGINT."""
    base = free_udp_port_range(vehicles)
    argv = [sys.executable, "-m", "sim_bridge", "--base-port", str(base), *args]
    if "--mission" not in args and "--vehicles" not in args:
        argv += ["--vehicles", str(vehicles)]
    if "--fidelity" not in args:
        # the protocol tests check exact values against an exact vehicle; the firmware model
        # (the emulator's default) has tests of its own that ask for it
        argv += ["--fidelity", "ideal"]
    if "--lockstep" not in args:
        # every emulator of the suite runs in lockstep: its plain clients never answer a step,
        # so it is never waited for them, and a companion that does is never outrun
        argv.append("--lockstep")
    proc = await asyncio.create_subprocess_exec(
        *argv,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
        cwd=REPO_ROOT,
    )
    emu = EmulatorProcess(proc, base)
    assert proc.stdout is not None and proc.stderr is not None
    try:
        async with asyncio.timeout(READY_TIMEOUT_S):
            while True:
                raw = await proc.stdout.readline()
                if not raw:
                    err = await proc.stderr.read()
                    raise AssertionError(f"emulator exited before READY: {err.decode()[-2000:]}")
                line = raw.decode().strip()
                if line == "READY":
                    break
                emu.lines.append(line)
        yield emu
    finally:
        if proc.returncode is None:
            proc.send_signal(signal.SIGINT)
        async with asyncio.timeout(10.0):
            _, err = await proc.communicate()
        emu.stderr = err
    assert proc.returncode == 0, f"emulator exit status {proc.returncode}: {err.decode()[-2000:]}"


@pytest.fixture
def emulator() -> Callable[..., object]:
    return run_emulator
