"""Lockstep speed: how fast the emulator runs `--lockstep --speedup max` with N answering peers.

Starts ``python -m sim_bridge --lockstep --speedup max --vehicles N`` and, in this process, one
pymavlink peer per vehicle that does what a lockstep companion does each step: take the
LOCAL_POSITION_NED (asked at the control rate), send a velocity setpoint stamped with its
time_boot_ms and the TIMESYNC answer. Prints the simulated seconds per wall second for each N,
and the emulator's lockstep counters. With ``--stack`` it also times the whole `iapf run
--speedup max` of a mission (companions, bus barrier and all).

    PYTHONPATH=. python3 benchmarks/bench_lockstep.py [--vehicles 6 20] [--sim-s 20]
    PYTHONPATH=. python3 benchmarks/bench_lockstep.py --stack missions/paper_local_minimum.yaml
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

ROOT = Path(__file__).resolve().parents[1]
RATE_HZ = 25.0


class Peer(asyncio.DatagramProtocol):
    """One vehicle's controller: answers every position with a setpoint and a TIMESYNC."""

    def __init__(self, sysid: int) -> None:
        self.sysid = sysid
        self.mav = mavlink.MAVLink(None, srcSystem=200 + sysid, srcComponent=191)
        self.mav.robust_parsing = True
        self.transport: Any = None
        self.emulator: Any = None
        self.last_ms = -1
        self.answers = 0

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport

    def send(self, msg: Any) -> None:
        assert self.transport is not None
        self.transport.sendto(msg.pack(self.mav), self.emulator)

    def datagram_received(self, data: bytes, addr: Any) -> None:
        if self.emulator is None:
            self.emulator = addr
            interval_us = int(1e6 / RATE_HZ)
            self.send(
                self.mav.command_long_encode(
                    self.sysid, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, interval_us, 0, 0, 0, 0, 0,
                )
            )  # fmt: skip
        for msg in self.mav.parse_buffer(data) or []:
            if msg.get_type() != "LOCAL_POSITION_NED" or msg.time_boot_ms <= self.last_ms:
                continue
            self.last_ms = msg.time_boot_ms
            self.send(
                self.mav.set_position_target_local_ned_encode(
                    msg.time_boot_ms, self.sysid, 1, mavlink.MAV_FRAME_LOCAL_NED, 3079,
                    0, 0, 0, 0.0, 0.0, 0.0, 0, 0, 0, 0, 0,
                )
            )  # fmt: skip
            self.send(self.mav.timesync_encode(0, msg.time_boot_ms * 1_000_000))
            self.answers += 1


async def emulator_speed(n: int, sim_s: float, fidelity: str) -> dict[str, Any]:
    loop = asyncio.get_running_loop()
    # the emulator sends vehicle i to 127.0.0.1:base + i
    base = _consecutive_udp_ports(n)
    peers = []
    for i in range(n):
        _, peer = await loop.create_datagram_endpoint(
            lambda i=i: Peer(i + 1), local_addr=("127.0.0.1", base + i)
        )
        peers.append(peer)
    with tempfile.TemporaryDirectory() as tmp:
        stats = Path(tmp) / "stats.json"
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "sim_bridge", "--vehicles", str(n), "--base-port", str(base),
            "--lockstep", "--speedup", "max", "--boot-s", "1", "--stats-out", str(stats),
            "--fidelity", fidelity,
            "--log-level", "warning",
            stdout=subprocess.DEVNULL, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
        )  # fmt: skip
        try:
            t0 = time.perf_counter()
            while min(p.last_ms for p in peers) < 1000 * sim_s:
                await asyncio.sleep(0.05)
                if time.perf_counter() - t0 > 30 * sim_s:
                    break
        finally:
            proc.send_signal(signal.SIGINT)
            await proc.wait()
        result: dict[str, Any] = json.loads(stats.read_text())
    for p in peers:
        assert p.transport is not None
        p.transport.close()
    return result


def _consecutive_udp_ports(n: int) -> int:
    import socket

    for _ in range(100):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            base = int(s.getsockname()[1])
        socks = []
        try:
            for i in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + i))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError(f"no {n} consecutive free UDP ports")


def stack_speed(mission: Path) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        t0 = time.perf_counter()
        rc = subprocess.call(
            [sys.executable, "-m", "companion", "run", str(mission), "--speedup", "max",
             "--out", str(out), "--no-plots"],
            cwd=ROOT, stdout=subprocess.DEVNULL, env={**os.environ, "PYTHONPATH": str(ROOT)},
        )  # fmt: skip
        wall = time.perf_counter() - t0
        summary = json.loads((out / "summary.json").read_text())
        emu = summary.get("emulator", {})
        print(
            f"iapf run {mission.name} --speedup max: exit {rc}, reached {summary['reached']}, "
            f"time to goal {summary.get('time_to_goal_s')}, emulator speed-up "
            f"{emu.get('speedup_achieved', 0):.2f} x, lockstep {emu.get('lockstep')}, "
            f"wall {wall:.1f} s"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, nargs="*", default=[6, 20])
    ap.add_argument("--sim-s", type=float, default=20.0, help="simulated seconds per run")
    ap.add_argument("--fidelity", choices=("firmware", "ideal"), default="firmware")
    ap.add_argument("--stack", type=Path, default=None, metavar="MISSION")
    args = ap.parse_args()
    for n in args.vehicles:
        r = asyncio.run(emulator_speed(n, args.sim_s, args.fidelity))
        lock = r["lockstep"]
        print(
            f"{n:3d} vehicles ({args.fidelity}): {r['sim_s']:.1f} simulated s in {r['wall_s']:.1f} wall s = "
            f"{r['speedup_achieved']:.2f} x real time (lockstep waits {lock['waits']}, "
            f"timeouts {lock['timeouts_total']})"
        )
    if args.stack is not None:
        stack_speed(args.stack)


if __name__ == "__main__":
    main()
