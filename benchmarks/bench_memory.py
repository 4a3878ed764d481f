"""Companion memory on a long flight: its RSS after 1 and after 30 simulated minutes of streaming.

Flies a solo mission that lasts (900 m at 0.5 m/s) with `iapf run --speedup max --fidelity
ideal` (lockstep: as fast as the machine allows) and reads the companion's VmRSS from /proc
while its log says how far into the flight it is (its newest samples part). Flat memory means
the samples go to disk and leave memory (companion.fly.log) and nothing else grows per tick.

    PYTHONPATH=. python3 benchmarks/bench_memory.py [--minutes 1 30]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from companion.fly.log import PART_GLOB, load_samples

ROOT = Path(__file__).resolve().parents[1]
MISSION = """
schema_version: 1
name: long_solo
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
vehicles:
  - {id: L, start_m: [0.0, 0.0, 10.0]}
leader: L
target_m: [900.0, 0.0, 10.0]
on_arrival: hold
limits: {v_max_m_s: 0.5, geofence: {min_m: [-20.0, -20.0, 2.0], max_m: [920.0, 20.0, 30.0]}}
sim: {t_max_s: 2400.0}
"""


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError(f"no VmRSS for {pid}")


def companion_pid(run_pid: int) -> int | None:
    try:
        kids = Path(f"/proc/{run_pid}/task/{run_pid}/children").read_text().split()
    except FileNotFoundError:
        return None
    for pid in kids:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        if b"--vehicle" in argv:
            return int(pid)
    return None


def part_times(part: Path) -> np.ndarray:
    """The sample times of one log part, read as ``load_samples`` reads a killed companion's
    parts (their packed format is the log's business): from a folder holding only that part."""
    with tempfile.TemporaryDirectory() as tmp:
        shutil.copy(part, Path(tmp) / part.name)
        samples = load_samples(Path(tmp))
    return np.zeros(0) if samples is None else samples["t_s"]


def flown_s(folder: Path, t0: list[float]) -> float:
    """Seconds of streaming so far: the newest part's last sample minus the first one's."""
    parts = sorted(folder.glob(PART_GLOB))
    if not parts:
        return 0.0
    try:
        if not t0:
            first = part_times(parts[0])
            if first.size == 0:
                return 0.0
            t0.append(float(first[0]))
        last = part_times(parts[-1])
        return float(last[-1]) - t0[0] if last.size else 0.0
    except (OSError, ValueError, KeyError):
        return 0.0  # a part being renamed in


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, nargs="*", default=[1.0, 30.0])
    args = ap.parse_args()
    marks = sorted(60.0 * m for m in args.minutes)
    with tempfile.TemporaryDirectory() as tmp:
        mission = Path(tmp) / "long_solo.yaml"
        mission.write_text(MISSION)
        out = Path(tmp) / "run"
        proc = subprocess.Popen(
            [sys.executable, "-m", "companion", "run", str(mission), "--speedup", "max",
             "--fidelity", "ideal", "--out", str(out), "--no-plots", "--timeout", "7200"],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
        )  # fmt: skip
        t_wall0 = time.perf_counter()
        t0: list[float] = []
        results: list[tuple[float, int, float]] = []
        try:
            while marks and proc.poll() is None:
                time.sleep(1.0)
                pid = companion_pid(proc.pid)
                if pid is None:
                    continue
                flown = flown_s(out / "vehicles" / "L", t0)
                if flown >= marks[0]:
                    rss = rss_kb(pid)
                    wall = time.perf_counter() - t_wall0
                    results.append((flown, rss, wall))
                    print(
                        f"after {flown / 60:5.1f} simulated min of streaming: companion RSS "
                        f"{rss / 1024:6.1f} MiB  (wall {wall:6.1f} s, {flown / wall:.1f} x)",
                        flush=True,
                    )
                    marks.pop(0)
            if marks:
                print(
                    f"bench_memory: the run ended (exit {proc.returncode}) before "
                    f"{marks[0] / 60:g} simulated min of streaming; its folder: {out}",
                    file=sys.stderr,
                )
        finally:
            proc.terminate()  # it holds, merges the 30 min of parts and writes the report
            try:
                proc.wait(600)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    if len(results) >= 2:
        (_, a, _), (_, b, _) = results[0], results[-1]
        print(f"growth: {100.0 * (b - a) / a:+.1f} % ({(b - a) / 1024:+.1f} MiB)")


if __name__ == "__main__":
    main()
