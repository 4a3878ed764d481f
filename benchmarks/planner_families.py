"""Planner families: does the planner hold beyond the missions it was tuned on?

Builds scenario families programmatically (through the mission schema), flies each in the
ideal-model simulator with escape ``none`` (traditional APF) and ``rotating`` (IAPF), and prints
the success rate per family for both. Success = the leader reached the target with the
followers in their slots (the core's arrived test) and no collision (vehicle-obstacle contact or
two vehicles closer than the mission's minimum separation).

Families (leader starts at the origin of the horizontal plane, flies east 200 m):
  collinear   one ball exactly on the start-target line (sizes, distances, a climbing line)
  concave     a cup / U of balls opening towards the start (2-D U and 3-D bowls)
  goal_near   the target a few metres from a ball surface (behind, beside, below it)
  narrow_gap  two balls with a gap narrower / wider than the formation, centred or offset
  random      seeded random fields of three densities, several seeds each
  wall        a flat wall of overlapping balls across the line (3x3, 5x3, 7x2 balls)
  heading     the collinear trap flown north, north-west, south-west and climbing north-east
  sequence    two or three traps in a row on the line; a ball 6 m in front of the start
  swarm       other formations: 3 vehicles, 10 (lattice), 5 abreast, 3 stacked vertically

    python benchmarks/planner_families.py [--jobs N] [--json FILE] [--reports DIR] [--only F]
        [--method M] [--max-per-family K] [--set KEY=YAML]

Failing runs (and, with --all-reports, every run) get a full report folder with plots under
--reports (default runs/planner_families/).
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import sys
import time
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

if TYPE_CHECKING:
    from companion.mission import Mission

REPO = Path(__file__).resolve().parent.parent
BASE_MISSION = REPO / "missions" / "paper_local_minimum.yaml"
METHODS = ("none", "rotating")
CRUISE_Z = 20.0
TARGET_X = 200.0

# The paper's six-UAV formation (DESIGN.md section 3: bearing = theta / 2 off the rear axis).
PAPER_SLOTS = [
    {"vehicle": "F1", "distance_m": 10.0, "bearing_deg": 30.0},
    {"vehicle": "F2", "distance_m": 10.0, "bearing_deg": -30.0},
    {"vehicle": "F3", "distance_m": 20.0, "bearing_deg": 30.0},
    {"vehicle": "F4", "distance_m": 10.0 * math.sqrt(3.0), "bearing_deg": 0.0},
    {"vehicle": "F5", "distance_m": 20.0, "bearing_deg": -30.0},
]


@dataclass(frozen=True)
class Scenario:
    family: str
    name: str
    target_m: tuple[float, float, float]
    balls: tuple[tuple[tuple[float, float, float], float], ...] = ()
    random: dict[str, Any] | None = None
    start_z_m: float = CRUISE_Z
    slots: tuple[dict[str, Any], ...] | None = None  # None: the paper's six-UAV formation


# ---------------------------------------------------------------- scenario families


def _collinear() -> Iterator[Scenario]:
    for radius, x in ((5.0, 60.0), (10.0, 60.0), (10.0, 100.0), (20.0, 100.0), (30.0, 110.0)):
        yield Scenario(
            "collinear",
            f"collinear_r{radius:g}_x{x:g}",
            (TARGET_X, 0.0, CRUISE_Z),
            (((x, 0.0, CRUISE_Z), radius),),
        )
    # a climbing line: start z 20, target z 50, ball centre exactly on the 3-D segment
    s = 0.5
    yield Scenario(
        "collinear",
        "collinear_climb_r12",
        (TARGET_X, 0.0, 50.0),
        (((s * TARGET_X, 0.0, CRUISE_Z + s * 30.0), 12.0),),
    )


def _cup(
    name: str, centre_x: float, cup_r: float, ball_r: float, *, bowl: bool, z: float
) -> Scenario:
    """Balls on a half circle (U) or a half sphere (bowl) of radius cup_r, open to -x."""
    balls: list[tuple[tuple[float, float, float], float]] = []
    step = 1.6 * ball_r / cup_r  # angular spacing: neighbours overlap, no hole
    n_az = int(math.ceil(math.pi / step))
    elevations = [0.0]
    if bowl:
        n_el = int(math.ceil((math.pi / 2) / step))
        elevations = [k * (math.pi / 2) / n_el for k in range(-n_el, n_el + 1)]
    for el in elevations:
        ring = max(1, int(math.ceil(n_az * math.cos(el))))
        for k in range(ring + 1):
            az = -math.pi / 2 + k * math.pi / max(ring, 1)
            c = (
                centre_x + cup_r * math.cos(el) * math.cos(az),
                cup_r * math.cos(el) * math.sin(az),
                z + cup_r * math.sin(el),
            )
            balls.append(((round(c[0], 3), round(c[1], 3), round(c[2], 3)), ball_r))
    return Scenario("concave", name, (TARGET_X, 0.0, z), tuple(balls), start_z_m=z)


def _concave() -> Iterator[Scenario]:
    yield _cup("u_r15_b5", 100.0, 15.0, 5.0, bowl=False, z=CRUISE_Z)
    yield _cup("u_r25_b6", 100.0, 25.0, 6.0, bowl=False, z=CRUISE_Z)
    yield _cup("u_r35_b8", 110.0, 35.0, 8.0, bowl=False, z=CRUISE_Z)
    yield _cup("bowl_r18_b6", 100.0, 18.0, 6.0, bowl=True, z=45.0)
    yield _cup("bowl_r28_b8", 100.0, 28.0, 8.0, bowl=True, z=45.0)


def _goal_near() -> Iterator[Scenario]:
    t = (TARGET_X, 0.0, CRUISE_Z)
    for radius, gap in ((10.0, 2.0), (10.0, 5.0), (20.0, 2.0)):
        yield Scenario(
            "goal_near",
            f"behind_r{radius:g}_gap{gap:g}",
            t,
            (((TARGET_X + radius + gap, 0.0, CRUISE_Z), radius),),
        )
    yield Scenario(
        "goal_near", "beside_r8_gap3", t, (((TARGET_X + 4.0, 8.0 + 3.0 + 1.0, CRUISE_Z), 8.0),)
    )
    yield Scenario(
        "goal_near",
        "above_r12_gap3",
        t,
        (((TARGET_X, 0.0, CRUISE_Z + 12.0 + 3.0), 12.0),),
    )


def _narrow_gap() -> Iterator[Scenario]:
    t = (TARGET_X, 0.0, CRUISE_Z)
    radius = 10.0
    for gap, shift in ((6.0, 0.0), (12.0, 0.0), (20.0, 0.0), (30.0, 0.0), (12.0, 4.0)):
        half = gap / 2.0 + radius
        yield Scenario(
            "narrow_gap",
            f"gap{gap:g}" + (f"_shift{shift:g}" if shift else ""),
            t,
            (
                ((100.0, shift + half, CRUISE_Z), radius),
                ((100.0, shift - half, CRUISE_Z), radius),
            ),
        )


def _random() -> Iterator[Scenario]:
    for count in (25, 60, 100):
        for seed in (1, 2, 3, 4):
            yield Scenario(
                "random",
                f"random_n{count}_s{seed}",
                (TARGET_X, 0.0, CRUISE_Z),
                random={
                    "count": count,
                    "region_min_m": [30.0, -25.0, 8.0],
                    "region_max_m": [175.0, 25.0, 32.0],
                    "radius_range_m": [3.0, 9.0],
                    "seed": seed,
                    "min_gap_m": 6.0,
                },
            )


def _wall() -> Iterator[Scenario]:
    """A flat wall of overlapping balls across the line at x = 100, centred on the line."""
    for name, n_y, n_z in (("wall_3x3", 3, 3), ("wall_5x3", 5, 3), ("wall_7x2", 7, 2)):
        z0 = CRUISE_Z + 10.0  # high enough for the bottom row to clear the ground
        balls = []
        for iy in range(n_y):
            for iz in range(n_z):
                y = (iy - (n_y - 1) / 2) * 10.0
                z = z0 + (iz - (n_z - 1) / 2) * 10.0
                balls.append(((100.0, y, z), 6.0))
        yield Scenario("wall", name, (TARGET_X, 0.0, z0), tuple(balls), start_z_m=z0)


def _heading() -> Iterator[Scenario]:
    """The collinear trap flown in other directions (formation frame rotated, climbing)."""
    for bearing, dz in ((90.0, 0.0), (135.0, 0.0), (-120.0, 0.0), (45.0, 20.0)):
        b = math.radians(bearing)
        target = (TARGET_X * math.cos(b), TARGET_X * math.sin(b), CRUISE_Z + dz)
        centre = (target[0] / 2.0, target[1] / 2.0, CRUISE_Z + dz / 2.0)
        yield Scenario(
            "heading",
            f"bearing{bearing:g}" + (f"_climb{dz:g}" if dz else ""),
            tuple(round(c, 3) for c in target),  # type: ignore[arg-type]
            ((tuple(round(c, 3) for c in centre), 10.0),),  # type: ignore[arg-type]
        )


def _sequence() -> Iterator[Scenario]:
    """Several traps in a row: balls on the line one after the other, and near the start."""
    t = (TARGET_X, 0.0, CRUISE_Z)
    yield Scenario(
        "sequence",
        "two_on_line",
        t,
        (((70.0, 0.0, CRUISE_Z), 10.0), ((140.0, 0.0, CRUISE_Z), 10.0)),
    )
    yield Scenario(
        "sequence",
        "three_staggered",
        t,
        (
            ((60.0, 0.0, CRUISE_Z), 8.0),
            ((105.0, 3.0, CRUISE_Z), 10.0),
            ((150.0, -2.0, CRUISE_Z), 8.0),
        ),
    )
    yield Scenario("sequence", "start_near_r8", t, (((14.0, 0.0, CRUISE_Z), 8.0),))


def _lattice(rows: int) -> tuple[dict[str, Any], ...]:
    """Triangular lattice of side 10 behind the leader: row k holds k + 1 vehicles."""
    out: list[dict[str, Any]] = []
    for k in range(1, rows + 1):
        for m in range(k + 1):
            offset = [round(-k * 10.0 * math.sqrt(3.0) / 2.0, 4), (m - k / 2.0) * 10.0, 0.0]
            out.append({"vehicle": f"F{len(out) + 1}", "offset_m": offset})
    return tuple(out)


def _swarm() -> Iterator[Scenario]:
    """Other formations on the collinear trap and in a random field: 3, 10, abreast, stacked."""
    t = (TARGET_X, 0.0, CRUISE_Z)
    ball = (((100.0, 0.0, CRUISE_Z), 10.0),)
    three = (
        {"vehicle": "F1", "distance_m": 10.0, "bearing_deg": 30.0},
        {"vehicle": "F2", "distance_m": 10.0, "bearing_deg": -30.0},
    )
    abreast = tuple(
        {"vehicle": f"F{k + 1}", "offset_m": [0.0, y, 0.0]}
        for k, y in enumerate((10.0, -10.0, 20.0, -20.0))
    )
    stacked = (
        {"vehicle": "F1", "offset_m": [-10.0, 0.0, 6.0]},
        {"vehicle": "F2", "offset_m": [-10.0, 0.0, -6.0]},
    )
    yield Scenario("swarm", "three_collinear", t, ball, slots=three)
    yield Scenario("swarm", "ten_collinear", t, ball, slots=_lattice(3))
    yield Scenario("swarm", "abreast5_collinear", t, ball, slots=abreast)
    yield Scenario("swarm", "stacked3_collinear", t, ball, slots=stacked)
    yield Scenario(
        "swarm",
        "ten_random_n40",
        t,
        random={  # ends at x = 150: the lattice's final slots (x >= 174) stay clear
            "count": 40,
            "region_min_m": [30.0, -25.0, 8.0],
            "region_max_m": [150.0, 25.0, 32.0],
            "radius_range_m": [3.0, 8.0],
            "seed": 5,
            "min_gap_m": 6.0,
        },
        slots=_lattice(3),
    )
    yield Scenario(  # the field reaches the target area: final slots 4.1 m from a ball
        "swarm",
        "ten_random_n40_to_goal",
        t,
        random={
            "count": 40,
            "region_min_m": [30.0, -25.0, 8.0],
            "region_max_m": [175.0, 25.0, 32.0],
            "radius_range_m": [3.0, 8.0],
            "seed": 5,
            "min_gap_m": 6.0,
        },
        slots=_lattice(3),
    )


FAMILIES = {
    "collinear": _collinear,
    "concave": _concave,
    "goal_near": _goal_near,
    "narrow_gap": _narrow_gap,
    "random": _random,
    "wall": _wall,
    "heading": _heading,
    "sequence": _sequence,
    "swarm": _swarm,
}


# ---------------------------------------------------------------- missions


def base_mission() -> dict[str, Any]:
    """The paper mission's gains, limits, escape, tolerances and sim settings (or defaults)."""
    if BASE_MISSION.exists():
        data = yaml.safe_load(BASE_MISSION.read_text())
        return {
            k: data[k]
            for k in ("origin", "gains", "limits", "escape", "tolerances", "sim", "graph")
            if k in data
        }
    return {"origin": {"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488.0}}


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """``section.key=YAML`` items (e.g. ``gains.gnron={n: 2, s0_m: 5}``) set into ``data``."""
    data = copy.deepcopy(data)
    for item in overrides:
        path, _, value = item.partition("=")
        *parents, leaf = path.split(".")
        node = data
        for key in parents:
            node = node.setdefault(key, {})
        node[leaf] = yaml.safe_load(value)
    return data


def mission_dict(sc: Scenario, base: dict[str, Any]) -> dict[str, Any]:
    from companion.core.formation import rotation_z, slot_offset
    from companion.mission.schema import Slot

    start = (0.0, 0.0, sc.start_z_m)
    psi = math.atan2(sc.target_m[1] - start[1], sc.target_m[0] - start[0])
    rot = rotation_z(psi)
    vehicles: list[dict[str, Any]] = [{"id": "L", "start_m": list(start)}]
    slots = list(sc.slots) if sc.slots is not None else PAPER_SLOTS
    for slot in slots:
        off = rot @ slot_offset(Slot.model_validate(slot))
        vehicles.append(
            {
                "id": slot["vehicle"],
                "start_m": [round(start[k] + float(off[k]), 4) for k in range(3)],
            }
        )
    data = copy.deepcopy(base)
    data.update(
        {
            "schema_version": 1,
            "name": f"{sc.family}-{sc.name}",
            "vehicles": vehicles,
            "leader": "L",
            "target_m": list(sc.target_m),
            "formation": {"heading": "start_to_target", "slots": slots},
            "obstacles": {
                "balls": [{"center_m": list(c), "radius_m": r} for c, r in sc.balls],
                **({"random": sc.random} if sc.random else {}),
            },
        }
    )
    limits = dict(data.get("limits", {}))
    limits.pop("geofence", None)  # the families fly outside the paper missions' boxes
    data["limits"] = limits
    return data


# ---------------------------------------------------------------- running


def final_slot_clearance_m(mission: Mission) -> float | None:
    """Smallest obstacle clearance of a follower's slot once the leader is on the target [m].

    Slots closer than P_o to a ball are pushed off by the repulsion, so the follower can settle
    outside its slot tolerance: a property of the scenario, reported beside the verdict.
    """
    import numpy as np

    from companion.core.formation import formation_offsets, heading_rad, rotation_z

    if not mission.balls:
        return None
    offsets = (rotation_z(heading_rad(mission)) @ formation_offsets(mission).T).T
    slots = np.delete(np.asarray(mission.target_m) + offsets, mission.leader_index, axis=0)
    centres = np.array([b.center_m for b in mission.balls])
    radii = np.array([b.radius_m for b in mission.balls])
    gaps = np.linalg.norm(slots[:, None, :] - centres[None], axis=-1) - radii[None]
    return float(gaps.min()) - float(mission.limits.vehicle_radius_m)


def run_one(job: tuple[Scenario, str, str | None, bool, list[str]]) -> dict[str, Any]:
    from companion.mission import parse_mission
    from companion.report.simrun import run_simulation
    from companion.report.writer import build_summary, write_report

    sc, method, reports, all_reports, overrides = job
    data = apply_overrides(mission_dict(sc, base_mission()), overrides)
    mission = parse_mission(data, source=sc.name)
    run = run_simulation(mission, "rotating" if method == "rotating" else "none")
    mission, wall, fields = run.mission, run.wall_time_s, run.report_fields()
    summary = build_summary(mission, run.trajectory, wall_time_s=wall, **fields)
    success = bool(summary["reached"]) and summary["collisions"] == 0
    report_dir = None
    if reports is not None and (all_reports or not success):
        report_dir = str(Path(reports) / f"{mission.name}-{method}")
        write_report(Path(report_dir), mission, run.trajectory, wall_time_s=wall, **fields)
    keys = (
        "reached",
        "time_to_goal_s",
        "collisions",
        "min_clearance_m",
        "min_separation_m",
        "final_distance_to_target_m",
        "final_tracking_error_m",
        "max_tracking_error_m",
        "path_length_ratio",
        "shortest_path_m",
        "path_ratio_vs_shortest",
        "strict_reached",
        "escape_activations",
        "escape_duration_s",
        "obstructed_slots",
        "stop_reason",
        "sim_time_s",
        "wall_time_s",
    )
    return {
        "family": sc.family,
        "scenario": sc.name,
        "method": method,
        "success": success,
        "n_obstacles": summary["n_obstacles"],
        "final_slot_clearance_m": final_slot_clearance_m(mission),
        **{k: summary.get(k) for k in keys},
        "report": report_dir,
    }


def aggregate(rows: list[dict[str, Any]]) -> dict[str, dict[str, dict[str, Any]]]:
    table: dict[str, dict[str, dict[str, Any]]] = {}
    families = sorted({r["family"] for r in rows}, key=list(FAMILIES).index) + ["all"]
    for fam in families:
        table[fam] = {}
        for method in METHODS:
            sel = [r for r in rows if r["method"] == method and fam in ("all", r["family"])]
            times = [r["time_to_goal_s"] for r in sel if r["reached"]]
            vs = sorted(r["path_ratio_vs_shortest"] for r in sel if r["path_ratio_vs_shortest"])
            n = len(sel)
            table[fam][method] = {
                "runs": n,
                "success": sum(r["success"] for r in sel),
                "reached": sum(bool(r["reached"]) for r in sel),
                "with_collision": sum(r["collisions"] > 0 for r in sel),
                "collisions": sum(r["collisions"] for r in sel),
                "success_rate": sum(r["success"] for r in sel) / n if n else None,
                "mean_time_to_goal_s": sum(times) / len(times) if times else None,
                "strict": sum(bool(r["success"] and r["strict_reached"]) for r in sel),
                # leader path / lone-vehicle shortest path (companion/core/shortest.py)
                "median_path_vs_shortest": _median(vs),
            }
    return table


def _median(x: list[float]) -> float | None:
    if not x:
        return None
    k = len(x) // 2
    return x[k] if len(x) % 2 else 0.5 * (x[k - 1] + x[k])


def print_table(table: dict[str, dict[str, dict[str, Any]]]) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title="planner families: success = reached and no collision")
    t.add_column("family")
    t.add_column("runs", justify="right")
    for method in METHODS:
        t.add_column(f"{method}: success", justify="right")
        t.add_column("coll.", justify="right")
        t.add_column("mean t", justify="right")
        t.add_column("vs sp", justify="right")
    last = list(table)[-2] if len(table) > 1 else None
    for fam, by in table.items():
        cells = [fam, str(by[METHODS[0]]["runs"])]
        for method in METHODS:
            m = by[method]
            rate = m["success_rate"]
            mean_t = m["mean_time_to_goal_s"]
            cells += [
                f"{m['success']}/{m['runs']} {100 * rate:3.0f}%" if rate is not None else "-",
                str(m["with_collision"]),
                f"{mean_t:.1f} s" if mean_t else "-",
                _fmt(m["median_path_vs_shortest"], 3),
            ]
        t.add_row(*cells, end_section=fam == last)
    Console(width=130).print(t)
    print(
        "coll. = runs with at least one collision; mean t = mean time to goal of reached runs; "
        "vs sp = median leader path / lone-vehicle shortest path"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--jobs", type=int, default=1, help="worker processes (default 1)")
    ap.add_argument("--json", type=Path, default=REPO / "runs" / "planner_families.json")
    ap.add_argument("--reports", type=Path, default=REPO / "runs" / "planner_families")
    ap.add_argument("--all-reports", action="store_true", help="a report folder for every run")
    ap.add_argument("--only", action="append", choices=list(FAMILIES), help="run these families")
    ap.add_argument("--method", action="append", choices=METHODS, help="run these methods")
    ap.add_argument(
        "--max-per-family", type=int, default=None, metavar="K", help="first K scenarios of each"
    )
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=YAML",
        help="override a mission field in every scenario, e.g. gains.gnron='{n: 2, s0_m: 5}'",
    )
    args = ap.parse_args(argv)

    families = args.only or list(FAMILIES)
    methods = args.method or list(METHODS)
    scenarios = [sc for fam in families for sc in list(FAMILIES[fam]())[: args.max_per_family]]
    jobs = [
        (sc, m, str(args.reports), args.all_reports, args.set) for sc in scenarios for m in methods
    ]
    print(f"{len(scenarios)} scenarios x {len(methods)} methods = {len(jobs)} runs", flush=True)
    started = time.perf_counter()
    rows: list[dict[str, Any]] = []
    if args.jobs > 1:
        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            for row in pool.map(run_one, jobs):
                rows.append(row)
                _progress(row)
    else:
        for job in jobs:
            row = run_one(job)
            rows.append(row)
            _progress(row)
    elapsed = time.perf_counter() - started
    table = aggregate(rows)
    print_table(table)
    print(f"{len(rows)} runs in {elapsed:.1f} s wall")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(
        json.dumps(
            {
                "scenarios": [asdict(sc) for sc in scenarios],
                "runs": rows,
                "table": table,
                "overrides": args.set,
                "wall_time_s": elapsed,
            },
            indent=1,
        )
        + "\n"
    )
    print(f"results: {args.json}")
    return 0


def _progress(row: dict[str, Any]) -> None:
    verdict = "ok  " if row["success"] else "FAIL"
    t = row["time_to_goal_s"]
    print(
        f"  {verdict} {row['family']:<10} {row['scenario']:<22} {row['method']:<8} "
        f"reached={row['reached']!s:<5} coll={row['collisions']:<3} "
        f"t={'-' if t is None else f'{t:.1f}'} "
        f"dist={row['final_distance_to_target_m']:.1f} esc={row['escape_activations']} "
        f"slot_clear={_fmt(row['final_slot_clearance_m'])} "
        f"err={_fmt(row['final_tracking_error_m'])} "
        f"path={_fmt(row['path_length_ratio'], 3)} vs_sp={_fmt(row['path_ratio_vs_shortest'], 3)} "
        f"obstructed={','.join(row['obstructed_slots'] or []) or '-'} "
        f"wall={row['wall_time_s']:.2f}s",
        file=sys.stderr,
        flush=True,
    )


def _fmt(x: float | None, digits: int = 1) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


if __name__ == "__main__":
    raise SystemExit(main())
