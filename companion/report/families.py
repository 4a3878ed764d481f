"""Scenario families for the planner: generated missions that probe where a formation gets
through (``iapf sweep --family``, benchmarks/planner_families.py).

Each scenario is geometry only (the leader's start at the origin of the horizontal plane, the
target, the balls or a random field, the formation's slots); ``mission_doc`` puts it into a
mission document with the gains, limits, escape, tolerances and sim settings of a base
mission, so one family flies with the settings of any mission file.

Families (the leader flies east 200 m unless said otherwise):
  collinear   one ball exactly on the start-target line (sizes, distances, a climbing line)
  concave     a cup / U of balls opening towards the start (2-D U and 3-D bowls)
  goal_near   the target a few metres from a ball surface (behind, beside, below it)
  narrow_gap  two balls with a gap narrower / wider than the formation, centred or offset
  random      seeded random fields of three densities, several seeds each
  wall        a flat wall of overlapping balls across the line (3x3, 5x3, 7x2 balls)
  heading     the collinear trap flown north, north-west, south-west and climbing north-east
  sequence    two or three traps in a row on the line; a ball 6 m in front of the start
  swarm       other formations: 3 vehicles, 10 (lattice), 5 abreast, 3 stacked vertically
  vertical    3-D traps: a ball on a vertical climb, a ceiling over a ball on the line, a floor
              of balls under a descent, a ball over the target
  large       20 vehicles on a triangular lattice: one ball on the line, a wall, random fields
              of 5 and 12 % density
"""

from __future__ import annotations

import copy
import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from companion.report.sweep import Field

if TYPE_CHECKING:
    from companion.mission import Mission

CRUISE_Z = 20.0
TARGET_X = 200.0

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

    def field(end_x: float) -> dict[str, Any]:
        """40 balls of 3-8 m (seed 5) from x = 30 to ``end_x``."""
        return {
            "count": 40,
            "region_min_m": [30.0, -25.0, 8.0],
            "region_max_m": [end_x, 25.0, 32.0],
            "radius_range_m": [3.0, 8.0],
            "seed": 5,
            "min_gap_m": 6.0,
        }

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
        random=field(150.0),  # ends at x = 150: the lattice's final slots (x >= 174) stay clear
        slots=_lattice(3),
    )
    yield Scenario(  # the field reaches the target area: final slots 4.1 m from a ball
        "swarm",
        "ten_random_n40_to_goal",
        t,
        random=field(175.0),
        slots=_lattice(3),
    )


def _vertical() -> Iterator[Scenario]:
    """3-D traps: the line climbs steeply or descends, a ceiling of balls over a ball on the
    line (the way round is sideways, not up), a ball under the target."""
    yield Scenario(  # a 60 degree climb, the ball's centre on the line
        "vertical",
        "steep_climb_r10",
        (60.0, 0.0, 124.0),
        (((30.0, 0.0, 72.0), 10.0),),
    )
    yield Scenario(  # a descent of 40 m over 200 m, the ball on the line
        "vertical",
        "descent_r12",
        (TARGET_X, 0.0, 30.0),
        (((100.0, 0.0, 50.0), 12.0),),
        start_z_m=70.0,
    )
    ceiling = tuple(
        ((x, y, CRUISE_Z + 16.0), 8.0)
        for x in (70.0, 84.0, 98.0, 112.0, 126.0)
        for y in (-28.0, -14.0, 0.0, 14.0, 28.0)
    )
    yield Scenario(
        "vertical",
        "ceiling_over_r8",
        (TARGET_X, 0.0, CRUISE_Z),
        (((98.0, 0.0, CRUISE_Z), 8.0), *ceiling),
    )
    yield Scenario(  # the target 3 m above a ball: the lower slots lie beside it
        "vertical",
        "over_ball_r10_gap3",
        (TARGET_X, 0.0, 40.0),
        (((TARGET_X, 0.0, 40.0 - 13.0), 10.0),),
        start_z_m=40.0,
    )


def _lattice_n(count: int, side_m: float = 10.0) -> tuple[dict[str, Any], ...]:
    """``count`` followers on a triangular lattice of side ``side_m`` behind the leader, row
    by row (row k holds k + 1; the last row as far as ``count`` goes, from its middle out)."""
    out: list[dict[str, Any]] = []
    k = 0
    while len(out) < count:
        k += 1
        row = [(m - k / 2.0) * side_m for m in range(k + 1)]
        row.sort(key=abs)
        for y in row[: count - len(out)]:
            x = round(-k * side_m * math.sqrt(3.0) / 2.0, 4)
            out.append({"vehicle": f"F{len(out) + 1}", "offset_m": [x, round(y, 4), 0.0]})
    return tuple(out)


def _large() -> Iterator[Scenario]:
    """Twenty vehicles (a triangular lattice of side 10, 36 m across) on one ball on the line
    (0 of 3 before issue 11), a wall, and random fields of 5 and 12 % of the box's volume."""
    t = (TARGET_X, 0.0, CRUISE_Z)
    lattice = _lattice_n(19)
    for radius in (10.0, 20.0):
        yield Scenario(
            "large",
            f"twenty_collinear_r{radius:g}",
            t,
            (((100.0, 0.0, CRUISE_Z), radius),),
            slots=lattice,
        )
    wall = tuple(((100.0, y, CRUISE_Z), 6.0) for y in (-20.0, -10.0, 0.0, 10.0, 20.0))
    yield Scenario("large", "twenty_wall_5", t, wall, slots=lattice)
    lo, hi = (40.0, -30.0, 6.0), (150.0, 30.0, 34.0)  # ends 24 m before the last row's slots
    box = Field(lo, hi, (3.0, 8.0), 6.0)
    for density in (0.05, 0.12):
        count = box.count_for(density)
        for seed in (1, 2):
            yield Scenario(
                "large",
                f"twenty_random{round(100 * density)}_s{seed}",
                t,
                random={
                    "count": count,
                    "region_min_m": list(lo),
                    "region_max_m": list(hi),
                    "radius_range_m": [3.0, 8.0],
                    "seed": seed,
                    "min_gap_m": 6.0,
                },
                slots=lattice,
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
    "vertical": _vertical,
    "large": _large,
}


def scenarios(names: list[str] | None = None) -> list[Scenario]:
    """Every scenario of the families ``names`` (default all), family by family."""
    return [sc for name in (list(FAMILIES) if names is None else names) for sc in FAMILIES[name]()]


# settings a family's mission takes from the base mission; the geometry is the scenario's
SETTINGS = ("origin", "gains", "limits", "escape", "tolerances", "sim", "graph", "on_arrival")


def mission_doc(sc: Scenario, base: dict[str, Any]) -> dict[str, Any]:
    """The scenario as a mission document with the ``SETTINGS`` of the mission document
    ``base`` (its geofence dropped: the families fly outside any one mission's box)."""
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
    data = {k: copy.deepcopy(base[k]) for k in SETTINGS if k in base}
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
    limits = dict(data.get("limits") or {})
    limits.pop("geofence", None)  # the families fly outside the paper missions' boxes
    data["limits"] = limits
    return data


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
