"""How many vehicles one sim_bridge process serves in real time, and its CPU use.

For each fleet size N this starts ``python -m sim_bridge --vehicles N`` (PX4 personality, default
rates), listens on all N ports like N companions would, streams vel+acc setpoints to every
vehicle at ``--setpoints-hz`` (as the companions do), and measures over a window:

- the emulator's CPU use (user + system time from /proc, as % of one core),
- the real-time factor: simulated seconds (LOCAL_POSITION_NED.time_boot_ms of vehicle 0) per
  wall second; 1.00 means it keeps up,
- datagrams per second received from the emulator.

Second, the same work without the scheduler of a busy machine in the way ("core" mode): the
emulator in this process, stepped as fast as it goes for ``--sim-s`` simulated seconds, with real
``sendto`` of every datagram to a loopback sink and 20 Hz setpoints parsed per vehicle; reported
as CPU seconds per simulated second (1.0 = one core fully used in real time) and the fleet size
that would fill one core.

Usage: ``python benchmarks/bench_emulator.py [--sizes 6,50,100] [--window-s 8] [--mode both]``.
The machine may be shared; numbers are what this run measured.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import selectors
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mav  # noqa: E402

from companion.fly.supervisor import free_udp_base

REPO = Path(__file__).resolve().parent.parent
CLK_TCK = os.sysconf("SC_CLK_TCK")


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def measure(n: int, window_s: float, setpoints_hz: float, extra: list[str]) -> dict[str, float]:
    base = free_udp_base(n)
    socks = []
    sel = selectors.DefaultSelector()
    for i in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        s.bind(("127.0.0.1", base + i))
        s.setblocking(False)
        socks.append(s)
        sel.register(s, selectors.EVENT_READ, i)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sim_bridge",
            "--vehicles",
            str(n),
            "--base-port",
            str(base),
            "--log-level",
            "info",
            "--boot-s",
            "0",
            *extra,
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    assert proc.stdout is not None
    for line in proc.stdout:
        if line.strip() == b"READY":
            break
    parser = mav.MAVLink(None)
    enc = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    setpoints = [
        enc.set_position_target_local_ned_encode(
            0, i + 1, 1, 1, 3079, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0
        ).pack(enc)
        for i in range(n)
    ]
    peers: list[tuple[str, int] | None] = [None] * n
    received = 0
    sim_first: tuple[float, int] | None = None
    sim_last: tuple[float, int] | None = None
    warmup_s = 3.0
    t_start = time.monotonic()
    t_window = t_start + warmup_s
    cpu0 = None
    next_sp = t_start
    period = 1.0 / setpoints_hz if setpoints_hz > 0 else float("inf")
    while True:
        now = time.monotonic()
        if cpu0 is None and now >= t_window:
            cpu0, received = _cpu_s(proc.pid), 0
            sim_first = sim_last
        if now >= t_window + window_s:
            break
        if now >= next_sp:
            next_sp += period
            for i, addr in enumerate(peers):
                if addr is not None:
                    socks[i].sendto(setpoints[i], addr)
        for key, _ in sel.select(timeout=max(0.0, min(next_sp, t_window + window_s) - now)):
            i = key.data
            sock = key.fileobj
            assert isinstance(sock, socket.socket)
            while True:
                try:
                    data, addr = sock.recvfrom(2048)
                except BlockingIOError:
                    break
                received += 1
                peers[i] = addr
                if i == 0:
                    for msg in parser.parse_buffer(data) or []:
                        if msg.get_type() == "LOCAL_POSITION_NED":
                            sim_last = (time.monotonic(), int(msg.time_boot_ms))
    cpu1 = _cpu_s(proc.pid)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=20)
    own = re.search(rb"simulated ([0-9.]+) s in ([0-9.]+) wall s", err)
    for s in socks:
        s.close()
    assert sim_first is not None and sim_last is not None and cpu0 is not None
    wall = sim_last[0] - sim_first[0]
    rtf = (sim_last[1] - sim_first[1]) / 1000.0 / wall
    return {
        "vehicles": n,
        "cpu_percent": 100.0 * (cpu1 - cpu0) / window_s,
        # As seen by the receiver (lower if the receiver itself cannot keep up) ...
        "realtime_factor": rtf,
        # ... and by the emulator's own clock over its whole run (startup included).
        "own_realtime_factor": float(own.group(1)) / float(own.group(2)) if own else float("nan"),
        "datagrams_per_s": received / window_s,
    }


def measure_core(n: int, sim_s: float, setpoints_hz: float) -> float:
    """CPU seconds per simulated second for ``n`` vehicles, in this process."""
    sys.path.insert(0, str(REPO))
    from sim_bridge.config import from_args, parser
    from sim_bridge.server import Emulator

    cfg = from_args(parser().parse_args(["--vehicles", str(n), "--boot-s", "0"]))
    emu = Emulator(cfg)
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink_addr = sink.getsockname()
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    out.setblocking(False)

    class Sender:
        def write(self, buf: bytes) -> None:
            with contextlib.suppress(OSError):
                out.sendto(buf, sink_addr)

    for e in emu.encoders:
        e.file = Sender()
    enc = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    setpoints = [
        bytes(
            enc.set_position_target_local_ned_encode(
                0, i + 1, 1, 1, 3079, 0, 0, 0, 0.5, 0, 0, 0, 0, 0, 0, 0
            ).pack(enc)
        )
        for i in range(n)
    ]
    peer = ("127.0.0.1", 9)
    tick, t, next_sp = 0.01, 0.0, 0.0
    c0 = time.process_time()
    while t < sim_s - 1e-9:
        t += tick
        emu.advance(t)
        if setpoints_hz > 0 and t >= next_sp:
            next_sp += 1.0 / setpoints_hz
            for i in range(n):
                emu.on_datagram(i, setpoints[i], peer)
        emu.emit_telemetry()
    cpu = time.process_time() - c0
    sink.close()
    out.close()
    return cpu / sim_s


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--sizes", default="6,50,100", help="fleet sizes to measure (default 6,50,100)")
    ap.add_argument("--window-s", type=float, default=8.0)
    ap.add_argument("--setpoints-hz", type=float, default=20.0)
    ap.add_argument(
        "--find-max", action="store_true", help="then grow the fleet until it falls behind"
    )
    ap.add_argument("--mode", choices=("wire", "core", "both"), default="both")
    ap.add_argument("--sim-s", type=float, default=10.0, help="core mode: simulated s per size")
    args, extra = ap.parse_known_args()
    sizes = [int(x) for x in args.sizes.split(",")]
    if args.mode in ("core", "both"):
        print("core: CPU seconds per simulated second (telemetry + physics + 20 Hz setpoints in)")
        costs = {}
        for n in sizes:
            costs[n] = measure_core(n, args.sim_s, args.setpoints_hz)
            print(
                f"{n:>8} vehicles: {costs[n]:.3f} CPU s / sim s ({100 * costs[n]:.1f} % of one core)",
                flush=True,
            )
        if len(sizes) >= 2:
            a, b = min(sizes), max(sizes)
            per = (costs[b] - costs[a]) / (b - a)
            fixed = costs[a] - per * a
            print(
                f"  ~{1000 * per:.2f} ms CPU per vehicle per sim s + {1000 * fixed:.1f} ms fixed: "
                f"one core serves ~{int((1.0 - fixed) / per)} vehicles in real time "
                "(one process is capped at 250 vehicles: sysid = index + 1)"
            )
        if args.mode == "core":
            return 0
    print("wire: a real emulator process and N listening peers on loopback")
    print(f"{'vehicles':>8} {'cpu %':>7} {'rt(rx)':>7} {'rt(own)':>7} {'datagrams/s':>12}")
    results = []

    def run(n: int) -> dict[str, float]:
        r = measure(n, args.window_s, args.setpoints_hz, extra)
        results.append(r)
        print(
            f"{n:>8} {r['cpu_percent']:>7.1f} {r['realtime_factor']:>7.3f} "
            f"{r['own_realtime_factor']:>7.3f} {r['datagrams_per_s']:>12.0f}",
            flush=True,
        )
        return r

    for n in sizes:
        run(n)
    if args.find_max:
        n = max(int(x) for x in args.sizes.split(","))
        best = 0
        while n <= 250:
            r = run(n)
            if r["own_realtime_factor"] < 0.98 or r["cpu_percent"] > 95.0:
                break
            best = n
            n += 25
        print(f"largest fleet served in real time on one core: {best} vehicles")
    return 0


if __name__ == "__main__":
    sys.exit(main())
