"""Companion benchmarks: control-loop latency and CPU per vehicle; largest real-time swarm.

    python benchmarks/bench_companion.py [--sizes 6,12,20] [--speedup 1]

For each swarm size N it builds an N-vehicle mission (the demo's gains, a V/line formation),
runs `iapf run` at the given speed-up, and prints from the per-vehicle logs: telemetry-in ->
setpoint-out latency (median, p99), control ticks, missed ticks (overruns), the companions'
CPU use (from /proc, per vehicle, in % of one core), and whether the mission succeeded.
A size "flies in real time" at --speedup 1 when it succeeds with < 1 % missed ticks.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]


def mission(n: int) -> dict[str, object]:
    base = yaml.safe_load((ROOT / "missions" / "demo.yaml").read_text())
    vehicles = [{"id": "L", "start_m": [0.0, 0.0, 15.0]}]
    slots = []
    for k in range(1, n):
        row, side = (k + 1) // 2, (1 if k % 2 else -1)
        off = [-6.0 * row, 6.0 * row * side, 0.0]
        vehicles.append({"id": f"F{k}", "start_m": [off[0], off[1], 15.0]})
        slots.append({"vehicle": f"F{k}", "offset_m": [off[0], off[1], 0.0]})
    base.update(name=f"bench{n}", vehicles=vehicles, target_m=[60.0, 0.0, 15.0])
    base["formation"] = {"heading": "start_to_target", "slots": slots}
    base["obstacles"] = {"balls": []}
    span = 6.0 * (n // 2 + 1)
    base["limits"]["geofence"] = {
        "min_m": [-span - 20, -span - 20, 2.0],
        "max_m": [120.0, span + 20, 60.0],
    }
    return base


def run(n: int, speedup: float, broker: str | None) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        mfile = Path(tmp) / f"bench{n}.yaml"
        mfile.write_text(yaml.safe_dump(mission(n)))
        out = Path(tmp) / "run"
        t0 = time.perf_counter()
        proc = subprocess.run(
            [sys.executable, "-m", "companion", "run", str(mfile), "--speedup", f"{speedup:g}",
             "--out", str(out), "--no-plots", *(["--broker", broker] if broker else [])],
            capture_output=True, text=True, cwd=ROOT,
        )  # fmt: skip
        wall = time.perf_counter() - t0
        lat, ticks, over, cpu_pct = [], 0, 0, []
        for vdir in sorted((out / "vehicles").iterdir()):
            with np.load(vdir / "samples.npz") as z:
                lat.append(z["latency_ms"])
            for line in (vdir / "events.jsonl").read_text().splitlines():
                e = json.loads(line)
                if e["event"] == "end":
                    c = e["counters"]
                    ticks += c["ticks"]
                    over += c["overruns"]
                    cpu_pct.append(100.0 * c["cpu_s"] / max(c["wall_s"], 1e-9))
        all_lat = np.concatenate(lat) if lat else np.zeros(1)
        sfile = out / "summary.json"
        summary = json.loads(sfile.read_text()) if sfile.exists() else {}
        print(
            f"N={n:3d} speedup={speedup:g} broker={'mosquitto' if broker else 'amqtt'}: exit={proc.returncode} reached={summary.get('reached')} "
            f"latency median={np.median(all_lat):.2f} ms p99={np.percentile(all_lat, 99):.2f} ms; "
            f"ticks={ticks} missed={over} ({100.0 * over / max(ticks, 1):.1f} %); "
            f"CPU per companion={np.mean(cpu_pct):.1f} % of a core (incl. start-up); "
            f"wall={wall:.0f} s",
            flush=True,
        )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="3,6,12,20")
    ap.add_argument("--speedup", type=float, default=1.0)
    ap.add_argument(
        "--mosquitto", action="store_true", help="use a mosquitto on loopback, not embedded amqtt"
    )
    args = ap.parse_args()
    with contextlib.ExitStack() as stack:
        broker = stack.enter_context(mosquitto()) if args.mosquitto else None
        for n in (int(x) for x in args.sizes.split(",")):
            run(n, args.speedup, broker)


@contextlib.contextmanager
def mosquitto() -> Iterator[str]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with tempfile.TemporaryDirectory() as tmp:
        conf = Path(tmp) / "mosquitto.conf"
        conf.write_text(f"listener {port} 127.0.0.1\nallow_anonymous true\n")
        binary = shutil.which("mosquitto") or shutil.which("mosquitto", path="/usr/sbin")
        if binary is None:
            raise SystemExit("bench_companion: --mosquitto: mosquitto not found (PATH, /usr/sbin)")
        proc = subprocess.Popen([binary, "-c", str(conf)], stderr=subprocess.DEVNULL)
        try:
            time.sleep(0.5)  # benchmark script, not a test: a short start-up pause is fine
            yield f"mqtt://127.0.0.1:{port}"
        finally:
            proc.terminate()
            proc.wait()


if __name__ == "__main__":
    main()
