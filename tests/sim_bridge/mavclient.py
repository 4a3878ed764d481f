"""A plain pymavlink (mavutil) client, the way other people's scripts talk to an autopilot.

Blocking calls with deadlines (``recv_match(timeout=...)``) in synchronous tests; the emulator
runs as a real subprocess on loopback ports.
"""

from __future__ import annotations

import math
import os
import select
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from tests.support import free_udp_port_range  # noqa: E402

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
NAN = math.nan


@dataclass
class Proc:
    proc: subprocess.Popen[bytes]
    base_port: int
    lines: list[str] = field(default_factory=list)
    stderr: str = ""
    conns: list[Any] = field(default_factory=list)


@contextmanager
def emulator(*args: str, vehicles: int = 1) -> Iterator[Proc]:
    """Run ``python -m sim_bridge`` until READY; SIGINT it afterwards and require exit 0."""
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
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=REPO_ROOT)
    p = Proc(proc, base)
    assert proc.stdout is not None
    try:
        deadline = time.monotonic() + 15.0
        buf = b""
        while b"READY\n" not in buf:
            left = deadline - time.monotonic()
            assert left > 0, f"no READY from the emulator: {buf!r}"
            ready, _, _ = select.select([proc.stdout], [], [], left)
            if ready:
                chunk = os.read(proc.stdout.fileno(), 4096)
                assert chunk, f"emulator exited: {proc.stderr.read() if proc.stderr else b''!r}"
                buf += chunk
        p.lines = [ln for ln in buf.decode().splitlines() if ln and ln != "READY"]
        yield p
    finally:
        for conn in p.conns:
            conn.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            _, err = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate()
        p.stderr = err.decode(errors="replace")
    assert proc.returncode == 0, f"emulator exit status {proc.returncode}: {p.stderr[-2000:]}"


def connect(emu: Proc, index: int = 0, sysid: int = 255, compid: int = 190) -> Any:
    """Listen on 127.0.0.1:base+index (vehicle ``index`` sends there); wait for its heartbeat."""
    port = emu.base_port + index
    conn = mavutil.mavlink_connection(
        f"udpin:127.0.0.1:{port}",
        source_system=sysid,
        source_component=compid,
        dialect="ardupilotmega",
    )
    emu.conns.append(conn)
    # Room for a few seconds of telemetry if this (test) process is descheduled for a while.
    conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    hb = conn.wait_heartbeat(timeout=10)
    assert hb is not None, f"no heartbeat on port {port}"
    return conn


def recv(
    conn: Any, kind: str | list[str], timeout: float, pred: Callable[[Any], bool] | None = None
) -> Any:
    """The next message of ``kind`` that satisfies ``pred``, or fail after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise AssertionError(f"no {kind} within {timeout} s")
        msg = conn.recv_match(type=kind, blocking=True, timeout=left)
        if msg is not None and (pred is None or pred(msg)):
            return msg


def recv_timed(
    conn: Any, kind: str, timeout: float, pred: Callable[[Any], bool] | None = None
) -> tuple[Any, float]:
    """Like ``recv``, plus the vehicle time [s] at which the message was sent.

    That is the time_boot_ms of the last timestamped message before it in the stream (the stream
    keeps its order), so it does not depend on how far behind this client is.
    """
    deadline = time.monotonic() + timeout
    t_ms = -1
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise AssertionError(f"no {kind} within {timeout} s")
        msg = conn.recv_match(blocking=True, timeout=left)
        if msg is None:
            continue
        stamp = getattr(msg, "time_boot_ms", None)
        if stamp is not None:
            t_ms = int(stamp)
        if msg.get_type() == kind and (pred is None or pred(msg)) and t_ms >= 0:
            return msg, t_ms / 1000.0


def command(
    conn: Any,
    cmd: int,
    *params: float,
    target: int = 1,
    timeout: float = 3.0,
    attempts: int = 1,
) -> Any:
    """COMMAND_LONG with params (NaN for the rest); return its COMMAND_ACK.

    With ``attempts`` > 1 the command is resent (confirmation + 1) when no ack comes within
    ``timeout``, as MAVSDK and QGroundControl do over lossy links.
    """
    p = list(params) + [NAN] * (7 - len(params))
    for confirmation in range(attempts):
        conn.mav.command_long_send(target, 1, cmd, confirmation, *p)
        try:
            return recv(conn, "COMMAND_ACK", timeout, lambda m: m.command == cmd)
        except AssertionError:
            if confirmation == attempts - 1:
                raise
    raise AssertionError("unreachable")


def px4_mode(conn: Any, main: int, sub: int = 0) -> int:
    ack = command(conn, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 1, main, sub)
    return int(ack.result)


def ardu_mode(conn: Any, mode: int) -> int:
    ack = command(conn, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 1, mode)
    return int(ack.result)


def custom_mode(conn: Any, timeout: float = 3.0, sysid: int = 1) -> int:
    hb = recv(conn, "HEARTBEAT", timeout, lambda m: m.get_srcSystem() == sysid)
    return int(hb.custom_mode)


def wait_mode(conn: Any, want: int, timeout: float) -> None:
    recv(conn, "HEARTBEAT", timeout, lambda m: m.custom_mode == want)


def armed(hb: Any) -> bool:
    return bool(hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)


def wait_armable(conn: Any, timeout: float = 15.0) -> None:
    """SYS_STATUS reports the pre-arm check healthy (GPS fix, home)."""
    bit = mavutil.mavlink.MAV_SYS_STATUS_PREARM_CHECK
    recv(conn, "SYS_STATUS", timeout, lambda m: bool(m.onboard_control_sensors_health & bit))


def setpoint_local(
    conn: Any,
    t_ms: int,
    vel: tuple[float, float, float],
    acc: tuple[float, float, float],
    type_mask: int = 3079,
    frame: int = 1,
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0),
    target: int = 1,
) -> None:
    conn.mav.set_position_target_local_ned_send(
        t_ms, target, 1, frame, type_mask, *pos, *vel, *acc, 0.0, 0.0
    )


def answer_step(conn: Any, t_ms: int) -> None:
    """Answer the lockstep step at ``t_ms`` (docs/emulator.md, Lockstep): a TIMESYNC request
    stamped with the step's time, after this step's setpoint. A client that answers every
    position it reads is never outrun by the emulator, however late it runs on a busy
    machine, so what it measures does not depend on the load."""
    conn.mav.timesync_send(0, int(t_ms) * 1_000_000)


def leave_lockstep(conn: Any) -> None:
    """Stop answering steps: the emulator stops waiting for this client at once."""
    conn.mav.timesync_send(0, -1)
