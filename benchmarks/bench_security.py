"""Cost of the signed swarm bus: Ed25519 sign and verify per message and per companion.

    python benchmarks/bench_security.py [--sizes 6,20] [--fly]

Per message: CPU time to seal (sign) one state message and to open (verify + decode) it, beside
decoding the same message unsigned. Per companion at N vehicles (the bench_companion missions,
states at --state-rate Hz): it signs its own states and verifies the states of its graph
sources (neighbours and leader, from the mission's adjacency), so its extra CPU is
rate_out * sign + rate_in * (verify - decode). With --fly it also flies each size once with
`iapf run --insecure` and once signed at real time (the signed bus and MAVLink 2 signing,
`iapf run`'s default) and prints the companions' measured CPU (from their end events) for both.
Numbers measured: docs/security.md, Cost.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_companion import mission  # noqa: E402

from companion.core.params import control_params  # noqa: E402
from companion.mission.loader import load_mission  # noqa: E402
from companion.security.envelope import Signer, Verifier  # noqa: E402
from companion.security.keys import Ed25519PrivateKey  # noqa: E402
from companion.swarm import codec  # noqa: E402


def per_message(n: int = 3000) -> tuple[float, float, float]:
    """(sign, verify+decode, plain decode) CPU seconds per state message."""
    key = Ed25519PrivateKey.generate()
    signer, verifier = Signer("L", key), Verifier({"L": key.public_key()})
    m = codec.StateMsg("L", 1, 1.7e9, (12.3456, -7.5, 15.0), (4.2, 0.1, 0.0), "go", True, False,
                       None, (0.1, 0.0, 0.0), (12.3, -7.5, 15.0), (4.2, 0.1, 0.0))  # fmt: skip
    topic = "iapf/bench/L/state"
    body = codec.state_body(m)
    t0 = time.process_time()
    sealed = [signer.seal(topic, body) for _ in range(n)]
    t1 = time.process_time()
    for p in sealed:
        codec.state_from(verifier.open(topic, "L", p, "state"))
    t2 = time.process_time()
    plain = codec.encode_state(m)
    for _ in range(n):
        codec.decode_state(plain)
    t3 = time.process_time()
    return (t1 - t0) / n, (t2 - t1) / n, (t3 - t2) / n


def sources_per_vehicle(n: int, tmp: Path) -> list[int]:
    path = tmp / f"bench{n}.yaml"
    path.write_text(yaml.safe_dump(mission(n)))
    m = load_mission(path)
    p = control_params(m)
    out = []
    for i in range(n):
        src = set(np.flatnonzero(p.adjacency[i]).tolist()) | {p.leader}
        out.append(len(src - {i}))
    return out


def fly(n: int, tmp: Path, signed: bool) -> float:
    """Mean CPU per companion (% of a core) flying the N-vehicle mission once at real time."""
    path = tmp / f"bench{n}.yaml"
    out = tmp / f"run{n}-{'signed' if signed else 'insecure'}"
    subprocess.run(
        [sys.executable, "-m", "companion", "run", str(path), "--out", str(out), "--no-plots",
         *([] if signed else ["--insecure"])],
        capture_output=True, text=True, cwd=ROOT, check=False,
    )  # fmt: skip
    cpu = []
    for vdir in sorted((out / "vehicles").iterdir()):
        for line in (vdir / "events.jsonl").read_text().splitlines():
            e = json.loads(line)
            if e["event"] == "end":
                c = e["counters"]
                cpu.append(100.0 * c["cpu_s"] / max(c["wall_s"], 1e-9))
    return float(np.mean(cpu)) if cpu else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="6,20")
    ap.add_argument("--state-rate", type=float, default=10.0, help="states per vehicle [Hz]")
    ap.add_argument("--fly", action="store_true", help="also fly each size, insecure and signed")
    args = ap.parse_args()
    sign, verify, plain = per_message()
    print(f"per message: sign {sign * 1e6:.0f} us, verify+decode {verify * 1e6:.0f} us, "
          f"plain decode {plain * 1e6:.0f} us (CPU time)")  # fmt: skip
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        for n in (int(x) for x in args.sizes.split(",")):
            src = sources_per_vehicle(n, tmp)
            worst = max(src)
            rate_in = worst * args.state_rate
            extra = args.state_rate * sign + rate_in * (verify - plain)
            line = (
                f"N={n:2d}: a companion signs {args.state_rate:g} states/s and verifies up to "
                f"{rate_in:g}/s ({worst} sources, mean {np.mean(src):.1f}): "
                f"+{100 * extra:.2f} % of a core per companion"
            )
            if args.fly:
                line += f"; measured CPU per companion insecure {fly(n, tmp, False):.1f} %, "
                line += f"signed {fly(n, tmp, True):.1f} % of a core"
            print(line, flush=True)


if __name__ == "__main__":
    main()
