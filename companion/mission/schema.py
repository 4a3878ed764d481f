"""The mission file schema: pydantic models, frozen after loading, unknown keys refused.

Units are in the field names (``_m``, ``_m_s``, ``_deg``, ``_s``). Positions are in the mission
ENU frame (x east, y north, z up) anchored at ``origin``; the ground is the plane z = 0.
Every field, its unit and default is documented in docs/missions.md.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    Strict,
    ValidationError,
    model_validator,
)
from pydantic_core import InitErrorDetails, PydanticCustomError

from companion.mission.lattice import lattice_offsets, lattice_starts

# A mission file is hostile input: every number is finite (``allow_inf_nan=False`` below) and
# bounded, every list and count has a ceiling, so that checking any file is quick and what passes
# cannot overflow the control law. The bounds are far beyond any real mission.
BIG = 1e6  # ceiling of gains, distances and times without a tighter physical bound
COORD_MAX_M = 1e5  # |x|, |y|, |z| in the mission ENU frame: 100 km from the origin
MAX_VEHICLES = 64  # one emulator UDP port and MAVLink sysid (1..255) per vehicle
MAX_BALLS = 500  # explicit balls, and again generated ones
MAX_RANDOM_TRIES = 20_000  # candidates the random-obstacle generator may draw

Num = Annotated[float, Strict(), Field(ge=-BIG, le=BIG)]
PosNum = Annotated[float, Strict(), Field(gt=0, le=BIG)]
NonNegNum = Annotated[float, Strict(), Field(ge=0, le=BIG)]
Deg = Annotated[float, Strict(), Field(ge=-360, le=360)]
Count = Annotated[int, Strict(), Field(ge=0, le=1_000_000)]
Coord = Annotated[float, Strict(), Field(ge=-COORD_MAX_M, le=COORD_MAX_M)]
Vec3 = tuple[Coord, Coord, Coord]
Ident = Annotated[str, Strict(), Field(pattern=r"^[A-Za-z0-9_-]{1,32}$")]
Speed = Annotated[float, Strict(), Field(gt=0, le=100)]  # [m/s]


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class Origin(_Model):
    """Geodetic origin of the mission ENU frame (WGS-84)."""

    lat_deg: Annotated[float, Strict(), Field(ge=-90, le=90)]
    lon_deg: Annotated[float, Strict(), Field(ge=-180, le=180)]
    alt_m: Annotated[float, Strict(), Field(ge=-1000, le=20000)]  # AMSL [m]


class Vehicle(_Model):
    """One vehicle; its index in ``Mission.vehicles`` is its emulator instance / sysid - 1."""

    id: Ident
    start_m: Vec3


class Slot(_Model):
    """A follower's place in the formation, relative to the leader.

    Either ``distance_m`` + ``bearing_deg`` (+ ``elevation_deg``) measured off the leader's
    rear axis, giving o = -d [cos e cos b, cos e sin b, sin e] in the formation frame
    (x forward, y left, z up; positive bearing = to the right, positive elevation = below),
    or an explicit ``offset_m`` in the formation frame.
    """

    vehicle: Ident
    distance_m: PosNum | None = None
    bearing_deg: Deg | None = None
    elevation_deg: Deg = 0.0
    offset_m: Vec3 | None = None

    @model_validator(mode="after")
    def _one_form(self) -> Slot:
        polar = self.distance_m is not None or self.bearing_deg is not None
        if self.offset_m is not None and polar:
            raise ValueError("give either offset_m or distance_m + bearing_deg, not both")
        if self.offset_m is None and (self.distance_m is None or self.bearing_deg is None):
            raise ValueError("expected offset_m, or both distance_m and bearing_deg")
        if self.offset_m is not None and self.elevation_deg != 0.0:
            raise ValueError("elevation_deg only goes with distance_m + bearing_deg")
        return self


class Lattice(_Model):
    """Generated followers on a lattice behind the leader (see docs/missions.md, lattice).

    ``triangular``: rows 1-2-3-... of side ``side_m`` (the paper's formation is its first two
    rows); ``square``: rows of ceil(sqrt(count)) abreast, ``side_m`` apart, the leader in the
    middle of the front row. A partial last row is filled from its middle outwards. The
    followers are named ``id_prefix`` 1, 2, ... and start at their slots around the leader.
    """

    shape: Literal["triangular", "square"] = "triangular"
    count: Annotated[int, Strict(), Field(ge=2, le=MAX_VEHICLES)]  # vehicles, leader included
    side_m: PosNum
    id_prefix: Annotated[str, Strict(), Field(pattern=r"^[A-Za-z_-][A-Za-z0-9_-]{0,20}$")] = "F"


class Formation(_Model):
    """Formation geometry and the rule that fixes its heading psi."""

    heading: Literal["start_to_target", "fixed"] = "start_to_target"
    heading_deg: Deg | None = None  # CCW from east (x axis), used when heading is "fixed"
    slots: Annotated[tuple[Slot, ...], Field(max_length=MAX_VEHICLES - 1)] = ()
    # generated followers and slots; expanded into ``vehicles`` and ``slots`` on loading (the
    # loaded Mission holds lattice = None and every vehicle and slot explicitly)
    lattice: Lattice | None = None


class Ball(_Model):
    """A ball obstacle."""

    center_m: Vec3
    radius_m: Annotated[float, Strict(), Field(gt=0, le=COORD_MAX_M)]


class RandomObstacles(_Model):
    """Seeded random ball field (deterministic for a given seed)."""

    count: Annotated[int, Strict(), Field(ge=0, le=MAX_BALLS)]
    region_min_m: Vec3
    region_max_m: Vec3
    radius_range_m: tuple[
        Annotated[float, Strict(), Field(gt=0, le=COORD_MAX_M)],
        Annotated[float, Strict(), Field(gt=0, le=COORD_MAX_M)],
    ]
    seed: Annotated[int, Strict(), Field(ge=0, lt=2**63)]
    min_gap_m: NonNegNum = 5.0  # surface to every start, and to the target
    min_spacing_m: NonNegNum = 0.0  # surface to surface between generated balls
    max_tries: Annotated[int, Strict(), Field(ge=1, le=MAX_RANDOM_TRIES)] = 10000


class Obstacles(_Model):
    """``obstacles: []`` (none) and ``obstacles: [BALL, ...]`` are short for ``balls:``."""

    balls: Annotated[tuple[Ball, ...], Field(max_length=MAX_BALLS)] = ()
    random: RandomObstacles | None = None

    @model_validator(mode="before")
    @classmethod
    def _list_is_balls(cls, data: object) -> object:
        return {"balls": data} if isinstance(data, list) else data


class Graph(_Model):
    """Who exchanges state with whom (eq. 2): formation forces act along these edges.

    ``radius`` and ``nearest`` are range-limited: a follower's neighbours are the vehicles whose
    slots lie within ``radius_m`` of its own, or its ``k`` nearest slots (either way plus the
    leader), so the cost per follower stays flat as the swarm grows.
    """

    kind: Literal["complete", "leader_star", "explicit", "radius", "nearest"] = "complete"
    edges: Annotated[
        tuple[tuple[Ident, Ident], ...], Field(max_length=MAX_VEHICLES * (MAX_VEHICLES - 1) // 2)
    ] = ()
    radius_m: PosNum | None = None  # with kind radius: slot-to-slot distance [m]
    k: Annotated[int, Strict(), Field(ge=1)] | None = None  # with kind nearest

    @model_validator(mode="after")
    def _range_fields(self) -> Graph:
        if self.kind == "radius" and self.radius_m is None:
            raise ValueError("kind 'radius' expected radius_m (slot-to-slot distance [m])")
        if self.kind == "nearest" and self.k is None:
            raise ValueError("kind 'nearest' expected k (number of nearest slots)")
        if self.radius_m is not None and self.kind != "radius":
            raise ValueError(f"radius_m only goes with kind 'radius' (kind is {self.kind!r})")
        if self.k is not None and self.kind != "nearest":
            raise ValueError(f"k only goes with kind 'nearest' (kind is {self.kind!r})")
        return self


class Gnron(_Model):
    """Bounded Ge-Cui goal factor sigma(s) = s^n / (s^n + s0^n), s = distance to goal."""

    n: Annotated[float, Strict(), Field(ge=1, le=8)] = 2.0
    s0_m: PosNum = 5.0


class Gains(_Model):
    k_a: NonNegNum = 10.0  # formation potential (eq. 5) [m/s^2 per m]
    k_t: NonNegNum = 1.0  # attraction (eq. 10) [1/s^2]
    k_r: NonNegNum = 500.0  # repulsion (eq. 12) [m^4/s^2]
    k_e: NonNegNum = 0.5  # base magnitude of the rotating field [m/s^2]
    k_d: NonNegNum = 1.5  # damping [1/s]
    p_o_m: PosNum = 15.0  # obstacle influence range P_o, surface distance [m]
    eta: NonNegNum = 0.3  # stall threshold on the resultant force (eq. 14) [m/s^2]
    d_star_m: PosNum = 5.0  # attraction turns conic beyond this distance [m]
    rho_min_m: PosNum = 0.05  # clearance clamp in the repulsion [m]
    # short-range repulsion between any two vehicles, whatever the graph
    k_v: NonNegNum = 200.0  # U = 1/2 k_v (1/rho - 1/P_v)^2, rho = r - 2 r_vehicle [m^4/s^2]
    p_v_m: PosNum = 4.0  # its range P_v (surface distance, capped per pair by the slots) [m]
    gnron: Gnron | None = Gnron()


class Box(_Model):
    min_m: Vec3
    max_m: Vec3


class Geofence(Box):
    """The box the swarm stays in: the companions clamp their setpoints to it, and each
    autopilot gets a fence that holds the whole box (companion/mavlink/fence.py) with
    ``breach_action`` (the autopilots' own default: return to launch, landing if it cannot)."""

    breach_action: Literal["rtl", "land", "hold", "report"] = "rtl"


class Limits(_Model):
    v_max_m_s: Speed = 5.0
    a_max_m_s2: Annotated[float, Strict(), Field(gt=0, le=1000)] = 4.0
    climb_m_s: Speed = 3.0
    descent_m_s: Speed = 2.0
    min_separation_m: NonNegNum = 2.0
    vehicle_radius_m: NonNegNum = 0.5
    geofence: Geofence | None = None


class Guide(_Model):
    """The leader follows the lone-vehicle shortest path (companion/core/guide.py)."""

    enabled: bool = True
    clearance_m: NonNegNum = 0.0  # [m] off the balls, beyond vehicle radius + half width
    lookahead_m: PosNum = 12.0  # [m] along the path
    replan_m: PosNum = 10.0  # [m] off the path: planned again ...
    replan_s: PosNum = 2.0  # [s] ... at most this often
    # [m] the formation's half width counted in the growth, at most (null: all of it)
    half_width_max_m: NonNegNum | None = 12.0

    @model_validator(mode="before")
    @classmethod
    def _bool_is_enabled(cls, data: object) -> object:
        return {"enabled": data} if isinstance(data, bool) else data


class Escape(_Model):
    """The local-minimum escape: ``none`` is traditional APF, ``rotating`` the paper's IAPF."""

    method: Literal["none", "rotating"] = "rotating"  # ``escape: none`` is short for this
    stall_speed_m_s: NonNegNum = 0.3
    confirm_s: NonNegNum = 0.5
    progress_window_s: PosNum = 4.0
    progress_min_m: NonNegNum = 0.5
    oppose_cos: Annotated[float, Strict(), Field(ge=-1, le=1)] = 0.3
    release_cos: Annotated[float, Strict(), Field(ge=-1, le=1)] = 0.0
    timeout_s: PosNum = 30.0
    cooldown_s: NonNegNum = 2.0
    max_activations: Count = 20
    magnitude_ratio: NonNegNum = 1.0
    magnitude_cap_m_s2: PosNum = 10.0
    follower_min_error_m: NonNegNum = 6.0  # a follower closer than this to its slot never triggers
    # remembered escapes: no activation within memory_radius_m of max_repeats earlier ones
    memory_radius_m: NonNegNum = 10.0  # [m]; 0 forgets
    max_repeats: Count = 3
    guide: Guide = Guide()  # ``guide: true`` is short for ``guide: {enabled: true}``

    @model_validator(mode="before")
    @classmethod
    def _name_is_method(cls, data: object) -> object:
        return {"method": data} if isinstance(data, str) else data


class Tolerances(_Model):
    """When a vehicle counts as "in place". Real autopilots never hold a point exactly (PX4's
    estimate wanders about 0.5 m in hover, ArduCopter holds within about 0.1 m), so every test
    on the stack has a tolerance and, for arrival, a time it must hold."""

    goal_radius_m: PosNum = 1.0
    goal_speed_m_s: PosNum = 0.5
    slot_tolerance_m: PosNum = 0.5
    # a follower held off an obstructed slot counts as in it once its net force is below this
    settled_force_m_s2: PosNum = 0.3
    settle_s: NonNegNum = 2.0  # arrived only once the test has held this long (vehicle time)
    takeoff_m: PosNum = 1.0  # takeoff done within this of the start altitude
    assemble_m: PosNum = 1.0  # before "go": leader this close to its start, followers to slots
    assemble_speed_m_s: PosNum = 0.5  # ... and at most this fast
    start_m: PosNum = 3.0  # on the ground, horizontally this close to start_m, or no arming


class Faults(_Model):
    """What the emulator does to the vehicles and their links (`iapf emulate`'s fault options;
    `iapf run` passes them on, its own options override these). Emulator only."""

    loss: Annotated[float, Strict(), Field(ge=0.0, lt=1.0)] = 0.0  # per datagram, both ways
    latency_ms: Annotated[float, Strict(), Field(ge=0.0, le=10_000.0)] = 0.0  # one way
    jitter_ms: Annotated[float, Strict(), Field(ge=0.0, le=10_000.0)] = 0.0  # uniform 0..J extra
    gps_noise_m: Annotated[float, Strict(), Field(ge=0.0, le=100.0)] = 0.0  # GPS_RAW_INT, 1 sigma
    pos_drift_m: Annotated[float, Strict(), Field(ge=0.0, le=100.0)] = 0.0  # reported pos, 1 sigma
    wind_m_s: Annotated[float, Strict(), Field(ge=0.0, le=50.0)] = 0.0
    wind_from_deg: Annotated[float, Strict(), Field(ge=0.0, le=360.0)] = 270.0
    gust_m_s: Annotated[float, Strict(), Field(ge=0.0, le=50.0)] = 0.0  # 1 sigma
    # added to vehicle i's SYSTEM_TIME clock, in the order of `vehicles` (missing: 0) [s]
    clock_offsets_s: Annotated[
        list[Annotated[float, Strict(), Field(ge=-86_400.0, le=86_400.0)]],
        Field(max_length=10_000),
    ] = []


class Sim(_Model):
    dt_s: Annotated[float, Strict(), Field(ge=1e-4, le=1.0)] = 0.01
    t_max_s: Annotated[float, Strict(), Field(gt=0, le=86_400)] = 300.0
    sample_hz: Annotated[float, Strict(), Field(gt=0, le=1000)] = 20.0
    stall_stop_s: Annotated[float, Strict(), Field(gt=0, le=86_400)] = 30.0
    max_substeps: Annotated[int, Strict(), Field(ge=1, le=10_000)] = 64
    # the swarm's residual (leader to target + mean follower slot error) has not dropped by
    # escape.progress_min_m for this long: stop "stalled", whatever escapes are left
    give_up_s: Annotated[float, Strict(), Field(gt=0, le=86_400)] = 90.0
    faults: Faults = Faults()
    # the ideal simulator's wind and drift noise (companion/core/disturbance.py)
    seed: Annotated[int, Strict(), Field(ge=0, le=2**32 - 1)] = 0


class Mission(_Model):
    """A whole mission file. ``balls`` holds the explicit and the generated obstacles."""

    schema_version: Literal[1]
    name: Annotated[str, Strict(), Field(pattern=r"^[A-Za-z0-9_-]+$", max_length=64)]
    description: Annotated[str, Strict(), Field(max_length=10_000)] = ""
    origin: Origin
    vehicles: Annotated[tuple[Vehicle, ...], Field(min_length=1, max_length=MAX_VEHICLES)]
    leader: Ident
    target_m: Vec3
    on_arrival: Literal["hold", "land"] = "hold"
    formation: Formation = Formation()
    obstacles: Obstacles = Obstacles()
    graph: Graph = Graph()
    gains: Gains = Gains()
    limits: Limits = Limits()
    escape: Escape = Escape()
    tolerances: Tolerances = Tolerances()
    sim: Sim = Sim()

    _balls: tuple[Ball, ...] = PrivateAttr(default=())

    @model_validator(mode="after")
    def _expand_lattice(self) -> Mission:
        lat = self.formation.lattice
        if lat is None:
            return self
        _check_lattice(self, lat)
        lead = next(v for v in self.vehicles if v.id == self.leader)
        offsets = lattice_offsets(lat.shape, lat.count - 1, lat.side_m)
        ids = [f"{lat.id_prefix}{k + 1}" for k in range(len(offsets))]
        fixed = self.formation.heading_deg if self.formation.heading == "fixed" else None
        starts = lattice_starts(lead.start_m, self.target_m, fixed, offsets)
        vehicles = (lead, *(Vehicle(id=i, start_m=s) for i, s in zip(ids, starts, strict=True)))
        slots = tuple(Slot(vehicle=i, offset_m=o) for i, o in zip(ids, offsets, strict=True))
        formation = self.formation.model_copy(update={"slots": slots, "lattice": None})
        # frozen model: the expanded fields are set once, here, during validation
        object.__setattr__(self, "vehicles", vehicles)
        object.__setattr__(self, "formation", formation)
        return self

    @property
    def balls(self) -> tuple[Ball, ...]:
        """Every obstacle: the explicit balls, then the generated ones."""
        return self._balls

    @property
    def vehicle_ids(self) -> tuple[str, ...]:
        return tuple(v.id for v in self.vehicles)

    @property
    def leader_index(self) -> int:
        return self.vehicle_ids.index(self.leader)

    def with_escape(self, method: Literal["none", "rotating"]) -> Mission:
        """The same mission with another escape method (obstacles kept)."""
        new = self.model_copy(update={"escape": self.escape.model_copy(update={"method": method})})
        new._balls = self._balls
        return new


def _check_lattice(m: Mission, lat: Lattice) -> None:
    """The lattice must be the only source of followers and its spacing must be flyable."""
    problems: list[tuple[tuple[str, ...], str]] = []
    if [v.id for v in m.vehicles] != [m.leader]:
        problems.append(
            (("vehicles",), "expected only the leader with formation.lattice (it makes the rest)")
        )
    if m.formation.slots:
        problems.append((("formation", "slots"), "expected no slots with formation.lattice"))
    if lat.side_m < m.limits.min_separation_m:
        problems.append(
            (
                ("formation", "lattice", "side_m"),
                f"expected at least limits.min_separation_m = {m.limits.min_separation_m} m "
                f"(got {lat.side_m})",
            )
        )
    if any(f"{lat.id_prefix}{k}" == m.leader for k in range(1, lat.count)):
        problems.append(
            (("formation", "lattice", "id_prefix"), f"generated ids clash with leader {m.leader!r}")
        )
    if problems:
        raise ValidationError.from_exception_data(
            "Mission",
            [
                InitErrorDetails(
                    type=PydanticCustomError("lattice", "{why}", {"why": why}), loc=loc, input=None
                )
                for loc, why in problems
            ],
        )
