"""Benchmark of the control core: the vectorised step vs a per-pair Python loop, and how much
faster than real time the six-UAV paper missions simulate.

Run: python benchmarks/bench_core.py [--quick]
The loop (``loop_step``) is a straightforward scalar transcription of the same law
(companion/core/control.py + escape.py); tests/core/test_bench_agreement.py checks that both
give the same commands and escape states, so the ratio compares like with like.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from companion.core import EscapeState, control_params, control_step  # noqa: E402
from companion.core.simulator import simulate  # noqa: E402
from companion.core.types import ControlParams  # noqa: E402
from companion.mission import Mission, load_mission, parse_mission  # noqa: E402

Vec = list[float]


# --- the per-pair Python loop of the same law ------------------------------------------


def _sub(a: Vec, b: Vec) -> Vec:
    return [a[0] - b[0], a[1] - b[1], a[2] - b[2]]


def _dot(a: Vec, b: Vec) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a: Vec, b: Vec) -> Vec:
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def _scale(a: Vec, s: float) -> Vec:
    return [a[0] * s, a[1] * s, a[2] * s]


def _norm(a: Vec) -> float:
    return math.sqrt(_dot(a, a))


def _proj_off(x: Vec, n: Vec) -> Vec:
    return _sub(x, _scale(n, _dot(x, n)))


def loop_step(
    p: ControlParams, q_in: Any, v_in: Any, t: float, esc: EscapeState
) -> tuple[np.ndarray, EscapeState]:
    """u (N, 3) and the new escape state, computed vehicle by vehicle, pair by pair."""
    q = [list(map(float, row)) for row in q_in]
    v = [list(map(float, row)) for row in v_in]
    n, lead, ep = p.n, p.leader, p.escape
    centers = [list(map(float, c)) for c in p.centers_m]
    radii = [float(r) for r in p.radii_m]
    offsets = [list(map(float, o)) for o in p.offsets_m]
    target = list(map(float, p.target_m))
    active = [bool(x) for x in esc.active]
    axis = [list(map(float, a)) for a in esc.axis]
    since = [float(x) for x in esc.since_s]
    start_dist = [float(x) for x in esc.start_dist_m]
    cooldown = [float(x) for x in esc.cooldown_until_s]
    acts = [int(x) for x in esc.activations]
    cand_since = [float(x) for x in esc.candidate_since_s]
    win_start = [float(x) for x in esc.window_start_s]
    win_ref = [float(x) for x in esc.window_ref_m]
    no_prog = [bool(x) for x in esc.no_progress]
    u_out: list[Vec] = [[0.0, 0.0, 0.0] for _ in range(n)]
    f_total: list[Vec] = [[0.0, 0.0, 0.0] for _ in range(n)]
    reps: list[Vec] = [[0.0, 0.0, 0.0] for _ in range(n)]
    goals: list[Vec] = []
    for i in range(n):
        goals.append(target if i == lead else [q[lead][k] + offsets[i][k] for k in range(3)])
    for i in range(n):
        goal = goals[i]
        e = _sub(q[i], goal)
        s = _norm(e)
        sc = 1.0 if s <= p.d_star_m else p.d_star_m / max(s, 1e-12)
        fa = _scale(e, -p.k_t * sc)
        fr = [0.0, 0.0, 0.0]
        ur = 0.0
        for c, rad in zip(centers, radii, strict=True):
            dv = _sub(q[i], c)
            dist = _norm(dv)
            rho = dist - rad - p.vehicle_radius_m
            if rho <= p.p_o_m:
                rc = max(rho, p.rho_min_m)
                inv = 1.0 / rc - 1.0 / p.p_o_m
                f = p.k_r * inv / (rc * rc)
                w = f / max(dist, 1e-12)
                fr = [fr[k] + w * dv[k] for k in range(3)]
                ur += 0.5 * p.k_r * inv * inv + (
                    f * (p.rho_min_m - rho) if rho < p.rho_min_m else 0.0
                )
        if p.gnron_n > 0.0 and ur > 0.0 and i == lead:
            sn, s0n = s**p.gnron_n, p.gnron_s0_m**p.gnron_n
            sigma = sn / (sn + s0n)
            dsig = p.gnron_n * s ** (p.gnron_n - 1.0) * s0n / (sn + s0n) ** 2
            w = ur * dsig / max(s, 1e-12)
            fr = [sigma * fr[k] - w * e[k] for k in range(3)]
        ff = [0.0, 0.0, 0.0]
        for j in range(n):
            if j == i or not p.adjacency[i, j]:
                continue
            dv = _sub(q[i], q[j])
            r = max(_norm(dv), 1e-3)
            d = float(p.d_des_m[i, j])
            coef = p.k_a * (d * d / (r * r) - 1.0) / r
            ff = [ff[k] + coef * dv[k] for k in range(3)]
        reps[i] = fr
        f_total[i] = [fa[k] + fr[k] + ff[k] for k in range(3)]
    order = [lead] + [i for i in range(n) if i != lead]  # the leader's axis first
    lead_stuck = False
    f_esc: list[Vec] = [[0.0, 0.0, 0.0] for _ in range(n)]
    for i in order:
        fr = reps[i]
        to_goal = _sub(goals[i], q[i])
        dg = _norm(to_goal)
        fr_n = _norm(fr)
        near = fr_n > 1e-9
        done = t - win_start[i] >= ep.progress_window_s
        first = math.isnan(win_ref[i])
        ref = dg if first else win_ref[i]
        if done:
            no_prog[i] = (ref - dg) < ep.progress_min_m
        if done or first:
            win_ref[i] = dg
        if done:
            win_start[i] = t
        if i == lead:
            lead_stuck = no_prog[i] and dg > float(p.trigger_min_m[i])
        trig = float(p.trigger_min_m[i])
        if i != lead and lead_stuck:
            trig = ep.stuck_follower_min_m
        nh = _scale(fr, 1.0 / max(fr_n, 1e-9))
        gh = _scale(to_goal, 1.0 / max(dg, 1e-9))
        cosg = _dot(nh, gh)
        cand = near and cosg <= -ep.oppose_cos and dg > trig
        if cand:
            stalled = (
                _dot(f_total[i], f_total[i]) <= ep.eta**2 and _dot(v[i], v[i]) <= ep.stall_speed**2
            )
            cand = stalled or no_prog[i]
        if cand:
            cand_since[i] = t if math.isnan(cand_since[i]) else cand_since[i]
        else:
            cand_since[i] = math.nan
        release = active[i] and (
            not near
            or dg <= trig
            or (cosg > -ep.release_cos and dg < start_dist[i])
            or t - since[i] >= ep.timeout_s
        )
        if release:
            active[i] = False
            cooldown[i] = t + ep.cooldown_s
        if not ep.enabled:
            active[i] = False
        elif (
            cand
            and not active[i]
            and not release
            and t - cand_since[i] >= ep.confirm_s
            and t >= cooldown[i]
            and acts[i] < ep.max_activations
        ):
            t0 = _proj_off(gh, nh)
            for fb in (v[i], list(map(float, p.preferred_m)), [0.0, 0.0, 1.0]):
                if _norm(t0) >= 1e-3:
                    break
                t0 = _proj_off(fb, nh)
            ax = _cross(nh, t0)
            ax = _scale(ax, 1.0 / max(_norm(ax), 1e-9))
            old = axis[i]
            if _norm(_proj_off(gh, nh)) < 0.3 and _norm(old) > 0.5 and _norm(_cross(old, nh)) > 0.3:
                ax = old
            axis[i] = ax
            start_dist[i] = dg
            active[i] = True
            since[i] = t
            acts[i] += 1
            win_ref[i] = dg
            win_start[i] = t
            no_prog[i] = False
            cand_since[i] = math.nan
        if active[i] and near:
            eff = axis[i]
            la = axis[lead]
            if i != lead and _dot(la, la) > 0.25:
                c = _cross(la, nh)
                if _dot(c, c) > 0.01:
                    eff = la
            tan = _cross(eff, nh)
            tn = _norm(tan)
            if tn > 1e-6:
                th = _scale(tan, 1.0 / max(tn, 1e-9))
                back = max(0.0, -_dot(_sub(f_total[i], fr), th))
                mag = min(ep.k_e + ep.magnitude_ratio * fr_n + back, ep.magnitude_cap)
                f_esc[i] = _scale(th, mag)
    for i in range(n):
        vref = [0.0, 0.0, 0.0] if i == lead else v[lead]
        fd = _scale(_sub(v[i], vref), -p.k_d)
        tot = [f_total[i][k] + f_esc[i][k] + fd[k] for k in range(3)]
        nt = _norm(tot)
        s = min(1.0, p.a_max_m_s2 / max(nt, 1e-12))
        u_out[i] = _scale(tot, s)
    new = EscapeState(
        active=np.array(active),
        axis=np.array(axis),
        since_s=np.array(since),
        start_dist_m=np.array(start_dist),
        cooldown_until_s=np.array(cooldown),
        activations=np.array(acts, dtype=np.int64),
        candidate_since_s=np.array(cand_since),
        window_start_s=np.array(win_start),
        window_ref_m=np.array(win_ref),
        no_progress=np.array(no_prog),
    )
    return np.array(u_out), new


# --- scenarios -----------------------------------------------------------------------


def swarm_mission(n: int, m: int, seed: int = 0, gnron: bool = False) -> Mission:
    """N vehicles on a triangular lattice behind the leader, M random balls around them."""
    offsets: list[tuple[float, float, float]] = []
    row = 1
    while len(offsets) < n - 1:
        for k in range(row + 1):
            if len(offsets) < n - 1:
                offsets.append((-8.66 * row, 10.0 * (k - row / 2), 0.0))
        row += 1
    depth = 8.66 * row
    vehicles = [{"id": "L", "start_m": [0.0, 0.0, 40.0]}]
    slots = []
    for k, o in enumerate(offsets):
        vid = f"F{k + 1}"
        vehicles.append({"id": vid, "start_m": [o[0], o[1], 40.0 + o[2]]})
        slots.append({"vehicle": vid, "offset_m": list(o)})
    half = max(20.0, depth / 2 + 10)
    data: dict[str, Any] = {
        "schema_version": 1,
        "name": f"bench_{n}_{m}",
        "origin": {"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488.0},
        "vehicles": vehicles,
        "leader": "L",
        "target_m": [500.0, 0.0, 40.0],
        "formation": {"slots": slots},
        # the paper's law, pair by pair: the guide's path search is no pairwise sum
        "escape": {"method": "rotating", "guide": False},
        "obstacles": {
            "random": {
                "count": m,
                "region_min_m": [-depth - 60.0, -half - 60.0, 0.0],
                "region_max_m": [60.0, half + 60.0, 80.0],
                "radius_range_m": [0.5, 2.0],
                "seed": seed,
                "min_gap_m": 1.0,
                "max_tries": 20_000,  # the loader's bound
            }
        },
    }
    if gnron:
        data["gains"] = {"gnron": {"n": 2.0, "s0_m": 5.0}}
    return parse_mission(data, source="<bench>")


def _pair_times(vec: Any, loop: Any, rounds: int) -> tuple[float, float]:
    """Seconds per call of ``vec`` and ``loop``: the fastest single call of each, measured in
    alternation (20 vectorised calls, then one loop call, per round).

    The fastest, not the mean: the machine is shared, other processes only ever add time,
    and a single short call is the most likely to run between two preemptions.
    """
    vec()
    loop()
    best_vec = best_loop = math.inf
    for _ in range(rounds):
        for _ in range(20):
            t0 = time.perf_counter()
            vec()
            best_vec = min(best_vec, time.perf_counter() - t0)
        t0 = time.perf_counter()
        loop()
        best_loop = min(best_loop, time.perf_counter() - t0)
    return best_vec, best_loop


def bench_steps(rounds: int) -> None:
    print(f"control step: vectorised (numpy) vs per-pair Python loop, same law, best of {rounds}")
    print(f"{'N':>5} {'M':>6} {'vectorised':>12} {'loop':>12} {'ratio':>8}")
    for n in (6, 50, 200):
        for m in (10, 100, 1000):
            mis = swarm_mission(n, m)
            p = control_params(mis)
            rng = np.random.default_rng(1)
            q = np.array([v.start_m for v in mis.vehicles]) + rng.normal(0.0, 0.5, (n, 3))
            v = rng.normal(0.0, 1.0, (n, 3))
            esc = EscapeState.initial(n)
            vec, loop = _pair_times(
                lambda p=p, q=q, v=v, esc=esc: control_step(p, q, v, 1.0, esc),
                lambda p=p, q=q, v=v, esc=esc: loop_step(p, q, v, 1.0, esc),
                rounds,
            )
            print(f"{n:>5} {m:>6} {vec * 1e6:>10.1f}us {loop * 1e6:>10.0f}us {loop / vec:>7.1f}x")


def bench_missions(repeats: int) -> None:
    print("\nideal simulator, six-UAV paper missions (escape: rotating), best of", repeats)
    print("(CPU = this process's CPU time: what one core does when other processes compete)")
    print(
        f"{'mission':<22} {'dt':>6} {'sim time':>9} {'wall':>7} {'x wall':>7} {'CPU':>7} "
        f"{'x CPU':>7} {'steps':>6}"
    )
    for name in ("paper_local_minimum", "paper_complex", "paper_random"):
        m = load_mission(ROOT / "missions" / f"{name}.yaml")
        for dt in sorted({m.sim.dt_s, 0.01}, reverse=True):
            mm = m.model_copy(update={"sim": m.sim.model_copy(update={"dt_s": dt})})
            mm._balls = m._balls
            walls, cpus = [], []
            for _ in range(repeats):
                w0, c0 = time.perf_counter(), time.process_time()
                r = simulate(mm, escape="rotating")
                walls.append(time.perf_counter() - w0)
                cpus.append(time.process_time() - c0)
            w, c = min(walls), min(cpus)
            print(
                f"{name:<22} {dt:>6.3f} {r.sim_time_s:>8.1f}s {w:>6.2f}s {r.sim_time_s / w:>6.0f}x "
                f"{c:>6.2f}s {r.sim_time_s / c:>6.0f}x {r.steps:>6}"
            )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="shorter timings")
    ap.add_argument("--missions-only", action="store_true")
    args = ap.parse_args()
    if not args.missions_only:
        bench_steps(5 if args.quick else 15)
    bench_missions(1 if args.quick else 3)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
