"""Monte Carlo sweeps on the ideal model: one mission's settings over random ball fields of
several densities and seeds and over the scenario families of companion.report.families, each
escape method; one row per run, one table line per family (a density or a named family) and
method.

Pure apart from the simulations themselves: ``scenario`` builds a random field's mission
document, ``jobs`` / ``family_jobs`` the runs, ``run_one`` (picklable, for a process pool)
flies one, ``aggregate`` makes the table.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from companion.errors import MissionError

# Columns of sweep.csv, in order (every row has them; None where they do not apply).
ROW_KEYS = (
    "family",
    "scenario",
    "density",
    "escape",
    "seed",
    "n_obstacles",
    "success",
    "reached",
    "strict_reached",
    "stop_reason",
    "collisions",
    "min_separation_m",
    "min_clearance_m",
    "path_length_ratio",
    "path_ratio_vs_shortest",
    "time_to_goal_s",
    "final_distance_to_target_m",
    "max_tracking_error_m",
    "final_tracking_error_m",
    "escape_activations",
    "obstructed_slots",
    "sim_time_s",
    "wall_time_s",
    "error",
)


@dataclass(frozen=True, slots=True)
class Field:
    """Where the random balls go: an axis-aligned box [m] and the radius range [m]."""

    region_min_m: tuple[float, float, float]
    region_max_m: tuple[float, float, float]
    radius_range_m: tuple[float, float]
    min_gap_m: float

    def count_for(self, density: float) -> int:
        """Balls whose volumes add up to ``density`` of the box (overlaps not subtracted)."""
        a, b = self.radius_range_m
        mean_r3 = a**3 if b <= a else (b**4 - a**4) / (4.0 * (b - a))
        box = float(np.prod(np.subtract(self.region_max_m, self.region_min_m)))
        return round(density * box / (4.0 / 3.0 * math.pi * mean_r3))


def default_field(
    doc: dict[str, Any], points_m: Sequence[Sequence[float]], radius_range_m: tuple[float, float]
) -> Field:
    """The mission document's own ``obstacles.random`` box, else the box around ``points_m``
    (the starts and the target), 15 m wider on each side and 8 m higher and lower (the generator keeps
    ``min_gap_m`` clear of every start and of the target)."""
    obstacles = doc.get("obstacles")
    spec = obstacles.get("random") if isinstance(obstacles, dict) else None
    if isinstance(spec, dict):
        return Field(
            tuple(spec["region_min_m"]),
            tuple(spec["region_max_m"]),
            tuple(spec["radius_range_m"]),
            float(spec.get("min_gap_m", 5.0)),
        )
    pts = np.asarray(points_m, dtype=float)
    pad = np.array([15.0, 15.0, 8.0])
    lo, hi = pts.min(axis=0) - pad, pts.max(axis=0) + pad
    return Field(
        (float(lo[0]), float(lo[1]), float(lo[2])),
        (float(hi[0]), float(hi[1]), float(hi[2])),
        radius_range_m,
        5.0,
    )


def scenario(doc: dict[str, Any], field: Field, density: float, seed: int) -> dict[str, Any]:
    """The mission document with a random field of ``density`` drawn with ``seed`` (the
    mission's explicit balls kept, its own random field replaced)."""
    d = copy.deepcopy(doc)
    obstacles = d.get("obstacles")
    if isinstance(obstacles, list):
        obstacles = {"balls": obstacles}
    obstacles = dict(obstacles or {})
    obstacles.pop("random", None)
    count = field.count_for(density)
    if count:
        obstacles["random"] = {
            "count": count,
            "region_min_m": list(field.region_min_m),
            "region_max_m": list(field.region_max_m),
            "radius_range_m": list(field.radius_range_m),
            "seed": seed,
            "min_gap_m": field.min_gap_m,
        }
    d["obstacles"] = obstacles
    return with_seed(d, seed)


def with_seed(doc: dict[str, Any], seed: int) -> dict[str, Any]:
    """``doc`` with ``sim.seed`` (the wind and drift noise) set to ``seed``."""
    sim = doc.get("sim")
    doc["sim"] = {**(sim if isinstance(sim, dict) else {}), "seed": seed}
    return doc


def apply_overrides(doc: dict[str, Any], items: Sequence[str]) -> dict[str, Any]:
    """``doc`` with each ``KEY=YAML`` of ``items`` set (``escape.guide=false``: KEY a dotted
    path, missing mappings made); ValueError names an item whose path runs through a value
    that is not a mapping."""
    import yaml

    doc = copy.deepcopy(doc)
    for item in items:
        path, _, value = item.partition("=")
        *parents, leaf = path.split(".")
        node: Any = doc
        for key in parents:
            node = node.setdefault(key, {}) if isinstance(node, dict) else None
            if not isinstance(node, dict):
                raise ValueError(f"{item}: {key} is not a mapping in the mission")
        node[leaf] = yaml.safe_load(value)
    return doc


@dataclass(frozen=True, slots=True)
class Job:
    """One run: the mission document, what it is, the escape method. A random field's run has
    its density and seed; a family's its family and scenario name (density None, seed 0)."""

    doc: dict[str, Any]
    source: str
    density: float | None
    seed: int
    escape: str
    family: str = ""
    scenario: str = ""

    @property
    def what(self) -> str:
        """The run in words: "density 0.05, seed 3" or "family concave, scenario u_r15_b5"."""
        if self.density is None:
            return f"family {self.family}, scenario {self.scenario}"
        return f"density {self.density:g}, seed {self.seed}"

    @property
    def group(self) -> str:
        """Its table line (with the escape): the family's name, or "density 0.05"."""
        return self.family if self.density is None else f"density {self.density:g}"


def jobs(
    doc: dict[str, Any],
    field: Field,
    densities: Sequence[float],
    seeds: Sequence[int],
    escapes: Sequence[str],
    source: str,
) -> list[Job]:
    """Every (density, seed, escape) run, density-major."""
    out = []
    for density in densities:
        for seed in seeds:
            d = scenario(doc, field, density, seed)
            for esc in escapes:
                where = f"{source} [density {density:g}, seed {seed}]"
                out.append(
                    Job(d, where, density, seed, esc, f"density {density:g}", f"seed {seed}")
                )
    return out


def family_jobs(
    doc: dict[str, Any],
    families: Sequence[str],
    escapes: Sequence[str],
    source: str,
    seed: int = 0,
) -> list[Job]:
    """Every scenario of ``families`` (companion.report.families) with the settings of the
    mission document ``doc``, each escape method, family-major; ``seed`` draws the wind and
    drift noise."""
    from companion.report.families import mission_doc, scenarios

    out = []
    for sc in scenarios(list(families)):
        d = with_seed(mission_doc(sc, doc), seed)
        for esc in escapes:
            where = f"{source} [family {sc.family}, scenario {sc.name}]"
            out.append(Job(d, where, None, 0, esc, sc.family, sc.name))
    return out


def run_one(job: Job) -> dict[str, Any]:
    """Fly one job in the ideal-model simulator; its row (``ROW_KEYS``). A mission the
    generator cannot build (e.g. no room for the balls) is a row with ``error`` set."""
    from companion.mission import parse_mission
    from companion.report.simrun import run_simulation
    from companion.report.writer import build_summary

    row: dict[str, Any] = dict.fromkeys(ROW_KEYS)
    row.update(
        family=job.group,
        scenario=job.scenario,
        density=job.density,
        escape=job.escape,
        seed=None if job.density is None else job.seed,
        success=False,
    )
    started = time.perf_counter()
    try:
        mission = parse_mission(job.doc, source=job.source)
    except MissionError as exc:
        row["error"] = "; ".join(exc.problems)
        row["wall_time_s"] = time.perf_counter() - started
        return row
    run = run_simulation(mission, "rotating" if job.escape == "rotating" else "none")
    s = build_summary(
        run.mission, run.trajectory, wall_time_s=run.wall_time_s, **run.report_fields()
    )
    for k in ROW_KEYS:
        if k in s:
            row[k] = s[k]
    row["success"] = bool(s["reached"]) and int(s["collisions"]) == 0
    row["obstructed_slots"] = " ".join(s["obstructed_slots"])
    row["wall_time_s"] = time.perf_counter() - started
    return row


def _percentiles(values: list[Any], qs: Sequence[float]) -> list[float | None]:
    x = np.array([v for v in values if isinstance(v, int | float) and math.isfinite(v)], float)
    if x.size == 0:
        return [None for _ in qs]
    return [float(v) for v in np.percentile(x, qs)]


def aggregate(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One entry per family (its name or density, and the escape), in first-seen order: runs,
    successes and their rate, strict arrivals, collisions, stop reasons, percentiles of the
    leader's path ratio to the straight line and to the lone-vehicle shortest path (runs that
    reached) and of the worst tracking error."""
    families: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in rows:
        name = r["family"] or f"density {r['density']:g}"
        families.setdefault((name, r["escape"]), []).append(r)
    table = []
    for (family, escape), sel in families.items():
        n = len(sel)
        ok = [r for r in sel if r["success"]]
        reached = [r for r in sel if r["reached"]]
        p50, p90 = _percentiles([r["path_length_ratio"] for r in reached], (50, 90))
        s50, s90 = _percentiles([r["path_ratio_vs_shortest"] for r in reached], (50, 90))
        e50, e90 = _percentiles([r["max_tracking_error_m"] for r in sel], (50, 90))
        t50 = _percentiles([r["time_to_goal_s"] for r in reached], (50,))[0]
        stops: dict[str, int] = {}
        for r in sel:
            key = "error" if r["error"] else str(r["stop_reason"])
            stops[key] = stops.get(key, 0) + 1
        table.append(
            {
                "family": family,
                "density": sel[0]["density"],
                "escape": escape,
                "runs": n,
                "success": len(ok),
                "success_rate": len(ok) / n if n else None,
                "strict_reached": sum(bool(r["strict_reached"]) for r in sel),
                "runs_with_collision": sum(int(r["collisions"] or 0) > 0 for r in sel),
                "collisions": sum(int(r["collisions"] or 0) for r in sel),
                "path_ratio_p50": p50,
                "path_ratio_p90": p90,
                "path_vs_shortest_p50": s50,
                "path_vs_shortest_p90": s90,
                "max_tracking_error_p50_m": e50,
                "max_tracking_error_p90_m": e90,
                "time_to_goal_p50_s": t50,
                "stop_reasons": stops,
            }
        )
    return table
