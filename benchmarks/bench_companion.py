"""Companion benchmarks: control-loop latency and CPU per vehicle; largest real-time swarm.

    python benchmarks/bench_companion.py [--sizes 20,30,40,50] [--graph nearest:2] [--mosquitto]
        [--speedup 1] [--no-lockstep]

For each swarm size N it builds an N-vehicle mission (the demo's gains, a V formation, the
``--graph``: complete, leader_star, radius:R or nearest:K), runs `iapf run` at the given
speed-up, and prints from the per-vehicle logs: telemetry-in -> setpoint-out latency (median,
p99), control ticks, missed ticks (overruns), the companions' CPU (over the whole process, and
in flight: from the offboard phase to the end, in % of one core and in ms per control tick,
followers and leader apart), the real-time factor in flight (simulated control time over wall
time), and whether the mission succeeded. A size "flies in real time" at --speedup 1 when it
succeeds with < 1 % missed ticks and a real-time factor in flight (control ticks over the
rate, per wall second, from offboard until go ends) of at least 0.95.

Baseline (README, 2026-12-14: complete graph, free-running clock, before lockstep): 20
vehicles with mosquitto, 5-7 % of a core per companion.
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


def mission(n: int, graph: dict[str, object] | None = None) -> dict[str, object]:
    """The N-vehicle bench mission: the demo's gains, a V behind the leader; ``graph`` the
    mission's ``graph:`` (default the demo's complete graph)."""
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
    if graph is not None:
        base["graph"] = graph
    span = 6.0 * (n // 2 + 1)
    base["limits"]["geofence"] = {
        "min_m": [-span - 20, -span - 20, 2.0],
        "max_m": [120.0, span + 20, 60.0],
    }
    return base


BASELINE = (
    "baseline (README, complete graph, free-running): 20 vehicles, 5-7 % of a core per companion"
)


def graph_arg(text: str) -> dict[str, object] | None:
    """``--graph``: complete (the demo's), leader_star, radius:R or nearest:K."""
    kind, _, value = text.partition(":")
    if kind == "complete":
        return None
    if kind == "leader_star":
        return {"kind": kind}
    if kind == "radius":
        return {"kind": kind, "radius_m": float(value)}
    if kind == "nearest":
        return {"kind": kind, "k": int(value)}
    raise argparse.ArgumentTypeError(
        f"--graph {text!r}: complete, leader_star, radius:R or nearest:K"
    )


def flight_cpu(events: list[dict[str, object]]) -> tuple[float, float, int] | None:
    """(CPU s, wall s, ticks) in flight: from the offboard phase to the first phase after go
    (arrived, hold, land, ...), else to the end; None without both ends."""
    marks = [e for e in events if e["event"] == "phase" and "cpu_s" in e]
    start = next((k for k, e in enumerate(marks) if e.get("phase") == "offboard"), None)
    if start is None:
        return None
    went = any(e.get("phase") == "go" for e in marks[start:])
    stop = next((e for e in marks[start + 1 :] if went and e.get("previous") == "go"), None)
    if stop is None:
        end = next((e for e in events if e["event"] == "end"), None)
        if end is None:
            return None
        c = end["counters"]
        assert isinstance(c, dict)
        stop = {"cpu_s": c["cpu_s"], "wall_s": c["wall_s"], "ticks": c["ticks"]}
    a = marks[start]
    return (float(stop["cpu_s"]) - float(a["cpu_s"]),  # type: ignore[arg-type]
            float(stop["wall_s"]) - float(a["wall_s"]),  # type: ignore[arg-type]
            int(stop["ticks"]) - int(a["ticks"]))  # type: ignore[call-overload]  # fmt: skip


def run(
    n: int,
    speedup: float,
    broker: str | None,
    graph: dict[str, object] | None = None,
    lockstep: bool = True,
    rate_hz: float = 25.0,
    keep: Path | None = None,
) -> tuple[bool, float, float]:
    """Fly N vehicles; (real time, followers' and leader's CPU in flight [% of a core])."""
    with tempfile.TemporaryDirectory() as scratch:
        tmp = scratch if keep is None else str(keep / f"n{n}")
        Path(tmp).mkdir(parents=True, exist_ok=True)
        mfile = Path(tmp) / f"bench{n}.yaml"
        mfile.write_text(yaml.safe_dump(mission(n, graph)))
        out = Path(tmp) / "run"
        t0 = time.perf_counter()
        proc = subprocess.run(
            [sys.executable, "-m", "companion", "run", str(mfile), "--speedup", f"{speedup:g}",
             "--out", str(out), "--no-plots", *(["--broker", broker] if broker else []),
             *([] if lockstep else ["--no-lockstep"])],
            capture_output=True, text=True, cwd=ROOT,
        )  # fmt: skip
        wall = time.perf_counter() - t0
        lat, ticks, over, cpu_pct = [], 0, 0, []
        fol_pct, fol_ms, lead_pct, lead_ms, rt = [], [], [], [], []
        vdirs = sorted((out / "vehicles").iterdir()) if (out / "vehicles").is_dir() else []
        for vdir in vdirs:
            if (vdir / "samples.npz").exists():
                with np.load(vdir / "samples.npz") as z:
                    lat.append(z["latency_ms"])
            events = [json.loads(x) for x in (vdir / "events.jsonl").read_text().splitlines()]
            for e in events:
                if e["event"] == "end":
                    c = e["counters"]
                    ticks += c["ticks"]
                    over += c["overruns"]
                    cpu_pct.append(100.0 * c["cpu_s"] / max(c["wall_s"], 1e-9))
            fl = flight_cpu(events)
            if fl is not None and fl[1] > 0 and fl[2] > 0:
                pct, ms = 100.0 * fl[0] / fl[1], 1000.0 * fl[0] / fl[2]
                if vdir.name == "L":
                    lead_pct.append(pct)
                    lead_ms.append(ms)
                else:
                    fol_pct.append(pct)
                    fol_ms.append(ms)
                rt.append(fl[2] / rate_hz / fl[1])
        all_lat = np.concatenate(lat) if lat else np.zeros(0)
        if all_lat.size == 0:  # no control sample at all (a failed start-up)
            all_lat = np.full(1, np.nan)
        sfile = out / "summary.json"
        summary = json.loads(sfile.read_text()) if sfile.exists() else {}
        missed = 100.0 * over / max(ticks, 1)
        rt_factor = float(np.median(rt)) if rt else 0.0
        ok = (
            proc.returncode == 0
            and bool(summary.get("reached"))
            and missed < 1.0
            and rt_factor >= 0.95
        )

        def mean(x: list[float]) -> float:
            return float(np.mean(x)) if x else float("nan")

        print(
            f"N={n:3d} graph={graph_name(graph)} {'lockstep' if lockstep else 'free-running'} "
            f"speedup={speedup:g} broker={'mosquitto' if broker else 'amqtt'}: "
            f"exit={proc.returncode} reached={summary.get('reached')} "
            f"latency median={np.median(all_lat):.2f} ms p99={np.percentile(all_lat, 99):.2f} ms; "
            f"ticks={ticks} missed={over} ({missed:.1f} %); "
            f"CPU per companion {mean(cpu_pct):.1f} % of a core (whole process); in flight: "
            f"followers {mean(fol_pct):.1f} % ({mean(fol_ms):.2f} ms/tick), "
            f"leader {mean(lead_pct):.1f} % ({mean(lead_ms):.2f} ms/tick); "
            f"real-time factor {rt_factor:.2f}; wall={wall:.0f} s; "
            f"{'REAL TIME' if ok else 'not real time'}",
            flush=True,
        )
        return ok, mean(fol_pct), mean(lead_pct)


def graph_name(graph: dict[str, object] | None) -> str:
    if graph is None:
        return "complete"
    extra = graph.get("radius_m", graph.get("k"))
    return str(graph["kind"]) + ("" if extra is None else f":{extra}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="20,30,40,50")
    ap.add_argument(
        "--graph",
        type=graph_arg,
        default=graph_arg("nearest:2"),
        help="complete, leader_star, radius:R or nearest:K (default nearest:2)",
    )
    ap.add_argument(
        "--no-lockstep",
        action="store_true",
        help="free-running emulator clock (as the README baseline was measured)",
    )
    ap.add_argument("--speedup", type=float, default=1.0)
    ap.add_argument(
        "--mosquitto", action="store_true", help="use a mosquitto on loopback, not embedded amqtt"
    )
    ap.add_argument("--keep", type=Path, help="keep each run's folder under this one")
    args = ap.parse_args()
    print(BASELINE, flush=True)
    largest, cpu = 0, ""
    with contextlib.ExitStack() as stack:
        broker = stack.enter_context(mosquitto()) if args.mosquitto else None
        for n in (int(x) for x in args.sizes.split(",")):
            ok, fol, lead = run(
                n, args.speedup, broker, args.graph, not args.no_lockstep, keep=args.keep
            )
            if ok and n > largest:
                largest = n
                cpu = f", {fol:.1f} % of a core per follower in flight, the leader {lead:.1f} %"
    print(f"largest real-time swarm with graph {graph_name(args.graph)}: {largest or 'none'} "
          f"of {args.sizes}{cpu} ({BASELINE})", flush=True)  # fmt: skip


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
