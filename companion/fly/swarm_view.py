"""One vehicle's view of the swarm, from what the bus holds: pure, on times it is given, no I/O.

Which vehicles were seen online, went offline and since when, which count as lost; the
leader's phase and outcome; whether the followers are ready and in their slots; the arming
gate; this vehicle's own in-slot, obstructed-slot and arrived-since rules; where a silent
neighbour may be (fly/lost.py). The runtime reads the bus and the link, calls these with the
vehicle time ``t`` (its autopilot's clock), the swarm clock ``now`` and, where a rule must also
hold in wall time (a broker restart takes wall time whatever the simulation speed-up), the
wall clock ``wall_s``, and acts on the answers; nothing here sleeps, sends or reads a clock.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Iterable, Mapping
from typing import Protocol

import numpy as np

from companion.core import SettleWindow, arrival
from companion.core.types import ControlParams
from companion.fly.clocks import ClockOffsets
from companion.fly.control import Balls, World
from companion.fly.lost import CoastModel, LostTrack, lost_ball, predict
from companion.fly.phases import SWARM_READY_PHASES, Phase
from companion.mission import Mission
from companion.swarm.codec import StateMsg, StatusMsg

#: A companion's arrival test uses the mission's tolerances as they are: the report takes the
#: companions' verdict (companion.fly.verdict), so no margin is needed for the two to agree,
#: and 80 % of them made PX4 arrivals (estimate wander near the 0.5 m slot tolerance) 30 s late.
ARRIVAL_MARGIN = 1.0
# a silent neighbour last seen in one of these may still be in the air: an obstacle
AIRBORNE_PHASES = frozenset(
    p.value for p in (*SWARM_READY_PHASES, Phase.OFFBOARD, Phase.TAKEOFF, Phase.HOLD)
) | {Phase.PAUSED.value, Phase.RTL.value}
# a vehicle whose status shows one of these during the swarm's start-up has ended its mission
ENDED_PHASES = frozenset({"failed", "hold", "land", "rtl", "done"})
#: how many times the GPS's reported horizontal accuracy (1 sigma) the start check adds to
#: tolerances.start_m: with the default 3 m and a 2 m wander reported as such, about 1 vehicle
#: in 500 is refused falsely (Rayleigh), not 1 in 3 as with 3 m alone; a receiver good to
#: 0.5 m widens it by 1 m only, so a vehicle booted on another's start is still refused
START_H_ACC_FACTOR = 2.0
#: a follower's in-slot flag is taken from its state when that is at most this old (our clock)
FLAG_STATE_AGE_S = 1.0
#: in go, a vehicle's arrival is judged this often [s] (its settle window's sample spacing;
#: the rule runs on the whole swarm's view, a tenth of a follower's CPU when run every tick)
JUDGE_PERIOD_S = 0.2
#: a silent vehicle is a ball where it is predicted now and at these times ahead [s]
LOST_LOOKAHEAD_S = (0.0, 0.5, 1.0, 1.5)
#: the detail of a vehicle that ended its start-up because another did: every vehicle then
#: names the one whose start-up failed first, whichever of the two statuses it saw first
_CHAINED = re.compile(r"^refused to start: (\S+ ended its start-up \(.*\))$")

#: What the view reports happened (event kind, fields), for the runtime to log.
Event = tuple[str, dict[str, object]]


class BusState(Protocol):
    """What the view reads of the swarm bus (companion.swarm.bus.SwarmBus has it)."""

    @property
    def connected(self) -> bool: ...

    @property
    def statuses(self) -> Mapping[str, StatusMsg]: ...

    @property
    def neighbours(self) -> Mapping[str, StateMsg]: ...


def extrapolate(
    st: StateMsg, now_s: float, max_age_s: float = 0.5, *, reference: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """A neighbour's position and velocity at ``now_s`` from its last state (constant
    commanded acceleration over the message's age, capped at ``max_age_s``); with
    ``reference`` its reference state when it sent one (else its measured state)."""
    ref = reference and st.q_ref_m is not None and st.v_ref_m_s is not None
    age = min(max(now_s - st.t_s - (st.ref_ahead_s if ref else 0.0), 0.0), max_age_s)
    q = np.asarray(st.q_ref_m if ref else st.q_m, dtype=float)
    v = np.asarray(st.v_ref_m_s if ref else st.v_m_s, dtype=float)
    if st.a_m_s2 is None:
        return q + age * v, v
    a = np.asarray(st.a_m_s2, dtype=float)
    return q + age * v + 0.5 * age * age * a, v + age * a


class SwarmView:
    """The swarm as vehicle ``vehicle_id`` of ``mission`` sees it; one instance per flight.

    ``sources`` are the vehicles whose states it flies on (its graph neighbours and the
    leader); ``clocks`` measures the neighbours' liveness and clock offsets (fly/clocks.py).
    A vehicle seen online in this run and offline for ``lost_grace_s`` (vehicle and wall
    time), with no state for ``neighbour_max_age_s``, is lost until its status is online again.
    """

    def __init__(
        self,
        mission: Mission,
        vehicle_id: str,
        *,
        digest: str,
        sources: Iterable[str],
        clocks: ClockOffsets,
        lost_grace_s: float,
        neighbour_max_age_s: float,
        lost_growth_m_s: float = 0.2,
        lost_radius_max_m: float = 10.0,
    ) -> None:
        self.mission = mission
        self.id = vehicle_id
        self.ids = mission.vehicle_ids
        self.index = self.ids.index(vehicle_id)
        self.leader_index = mission.leader_index
        self.lead_id = self.ids[self.leader_index]
        self.is_leader = self.index == self.leader_index
        self.digest = digest
        self.sources = frozenset(sources)
        self.clocks = clocks
        self.lost_grace_s = lost_grace_s
        self.max_age_s = neighbour_max_age_s
        self.lost_growth_m_s = lost_growth_m_s
        self.lost_radius_max_m = lost_radius_max_m
        self.start_m = np.asarray(mission.vehicles[self.index].start_m, dtype=float)
        self.tol = mission.tolerances
        self.lost: set[str] = set()
        self.seen_online: set[str] = set()
        self.offline_since: dict[str, tuple[float, float]] = {}  # (vehicle t, wall s)
        self.in_slot = False
        self.obstructed = False  # follower: settled off an obstructed slot (published)
        self._window: SettleWindow | None = None  # in go: this vehicle's arrival over time
        # (the control params, the same with the arrival margins): made once per params
        self._arrival_params: tuple[ControlParams, ControlParams] | None = None
        self._judged_at = -math.inf  # when the window last took a sample
        self.arrived_since: float | None = None
        self.best_dist = float("inf")
        self.best_t = 0.0
        self.lost_tracks: dict[str, tuple[int, LostTrack]] = {}

    # -- liveness -----------------------------------------------------------------------

    def age(self, vid: str, now: float) -> float:
        """How long ago (our clock) this neighbour's newest state came in: its liveness never
        depends on its clock agreeing with ours."""
        return self.clocks.receipt_age(vid, now)

    def observe_statuses(self, bus: BusState, t: float, now: float, wall_s: float) -> list[Event]:
        """Take in the statuses: seen online, offline since, lost, back."""
        events: list[Event] = []
        for vid, su in bus.statuses.items():
            if su.online:
                self.seen_online.add(vid)
                if vid in self.offline_since:
                    del self.offline_since[vid]
                    if vid in self.lost:
                        self.lost.discard(vid)
                        events.append(("vehicle_back", {"vehicle": vid}))
            elif vid in self.seen_online and vid != self.id:
                # A last-will can also come from a broker restart: lost only if it stays away.
                # The grace runs on vehicle time and on the wall clock both: a broker
                # restart takes wall time whatever the simulation speed-up.
                since, since_wall = self.offline_since.setdefault(vid, (t, wall_s))
                fresh = bus.neighbours.get(vid)
                if (
                    vid not in self.lost
                    and t - since >= self.lost_grace_s
                    and wall_s - since_wall >= self.lost_grace_s
                    and (fresh is None or self.age(vid, now) > self.max_age_s)
                ):
                    events.append(("vehicle_lost", {"vehicle": vid, "detail": su.detail}))
                    self.lost.add(vid)
        return events

    def ready(self, su: StatusMsg | None, now: float) -> bool:
        """Online, in a phase past the swarm wait, with a fresh status."""
        if su is None or not su.online or su.phase not in SWARM_READY_PHASES:
            return False
        return su.t_s is not None and abs(now - su.t_s) < 5.0

    def swarm_ready(self, statuses: Mapping[str, StatusMsg], now: float) -> bool:
        return all(self.ready(statuses.get(vid), now) for vid in self.ids if vid != self.id)

    # -- the leader and the followers ---------------------------------------------------

    def leader(self, bus: BusState, now: float) -> tuple[str | None, bool]:
        """The leader's phase (its fresh state's, else its status') and whether it reported
        the mission a success."""
        lead_id = self.lead_id
        lead_status = bus.statuses.get(lead_id)
        lead_state = bus.neighbours.get(lead_id)
        leader_phase = None
        if lead_state is not None and self.age(lead_id, now) < self.max_age_s:
            leader_phase = lead_state.phase
        elif lead_status is not None:
            leader_phase = lead_status.phase
        leader_success = (
            lead_status is not None and lead_status.detail.endswith("success")
        ) or leader_phase == "arrived"
        ended = ("hold", "land", "failed", "done")
        if (
            leader_phase in ended
            and not leader_success
            and (lead_status is None or lead_status.phase not in ended)
        ):
            # the retained status carries the leader's outcome: decide on it, not on a state
            # message that may have overtaken it
            leader_phase = None
        return leader_phase, leader_success

    @property
    def leader_lost(self) -> bool:
        return self.lead_id in self.lost

    def followers(
        self,
        statuses: Mapping[str, StatusMsg],
        neighbours: Mapping[str, StateMsg] | None = None,
        now: float = 0.0,
    ) -> tuple[bool, bool]:
        """(every follower not lost is ready, every follower not lost is in its slot).

        A follower's in-slot flag is its newest state's when that came in within
        ``FLAG_STATE_AGE_S`` (the states travel every tick and, in lockstep, in step with
        ours), else its status's; an offline status is never in its slot."""
        neighbours = neighbours or {}
        ready = in_slot = True
        for vid in self.ids:
            if vid in (self.id, self.lead_id) or vid in self.lost:
                continue
            f = statuses.get(vid)
            if f is None or not f.online:
                return False, False
            ready = ready and f.phase in ("ready", "go")
            st = neighbours.get(vid)
            fresh = st is not None and self.age(vid, now) <= FLAG_STATE_AGE_S
            in_slot = in_slot and (st.in_slot if fresh and st is not None else f.in_slot)
        return ready, in_slot

    # -- this vehicle's place -----------------------------------------------------------

    def judge_slot(
        self,
        params: ControlParams,
        q: np.ndarray,
        v: np.ndarray,
        now: float,
        neighbours: Mapping[str, StateMsg],
        world: World | None,
    ) -> None:
        """Set ``in_slot`` and ``obstructed``: with ``world`` (in go and arrived: the swarm
        on measured states) by the core's arrival rule, else by the assembly's tolerances."""
        if world is not None:
            # the core's one arrival rule (companion.core.arrival, as in `iapf simulate`), on
            # this vehicle's view of the swarm: a goal counts as obstructed only when an
            # obstacle really holds the vehicle off it, as near as it lets it be; on the
            # measured states (the report's), not on the references; this view (neighbours a
            # message old and extrapolated) differs from the report's time-aligned logs by a
            # few centimetres, and the report keeps both (``arrival_on_logs``)
            if self._arrival_params is None or self._arrival_params[0] is not params:
                self._arrival_params = (params, dataclasses.replace(
                    params,
                    goal_radius_m=ARRIVAL_MARGIN * params.goal_radius_m,
                    slot_tolerance_m=ARRIVAL_MARGIN * params.slot_tolerance_m,
                ))  # fmt: skip
            pa = self._arrival_params[1]
            if self._window is None:
                self._window = SettleWindow(pa, self.tol.settle_s, rows=np.array([self.index]))
            elif now - self._judged_at < JUDGE_PERIOD_S:
                return  # the window is sampled every JUDGE_PERIOD_S, not every tick
            self._judged_at = now
            if world.present[self.leader_index]:
                # over the last settle_s, as the simulator judges every vehicle (SettleWindow)
                verdict = arrival(pa, world.q_m, world.v_m_s, world.present, self._window.rows)
                self.in_slot = bool(self._window.add(now, verdict, world.v_m_s)[0])
                self.obstructed = bool(self._window.obstructed[0])
            else:
                self._window.reset()
                self.in_slot = self.obstructed = False
            return
        self._window = None  # a new go starts a new window
        # assembly is tighter: the ideal model starts exactly in place and at rest, and
        # plain APF's trap in front of a ball on the start-target line is a knife edge
        tol, slow = self.tol.assemble_m, self.tol.assemble_speed_m_s
        speed = float(np.linalg.norm(v))
        if self.is_leader:
            err = float(np.linalg.norm(q - self.start_m))
        else:
            err_f = self.tracking_error(params, q, now, neighbours)
            err = float("inf") if err_f is None else err_f
        self.in_slot = err <= tol and speed <= slow
        self.obstructed = False

    def arrived(self, t: float, going: bool, followers_in_slot: bool) -> bool:
        """Leader: in place with every follower in its slot while ``going`` (the report's
        rule); each one's flag is already its arrival over the last tolerances.settle_s
        (``judge_slot``), so touching the goal radius for one instant is not arriving.
        ``arrived_since``: when the window that arrived began."""
        if self.is_leader and going and self.in_slot and followers_in_slot:
            if self.arrived_since is None:
                self.arrived_since = t - self.tol.settle_s
            return True
        self.arrived_since = None
        return False

    def start_go(self, t: float) -> None:
        """The leader's progress to the target is measured from here."""
        self.best_dist, self.best_t = float("inf"), t

    def stalled(self, params: ControlParams, t: float, q: np.ndarray, escape_left: bool) -> bool:
        """Leader in go: no progress to the target for sim.stall_stop_s and no escape left to
        try (the simulator's rule)."""
        d = float(np.linalg.norm(q - params.target_m))
        if d < self.best_dist - self.mission.escape.progress_min_m:
            self.best_dist, self.best_t = d, t
        return t - self.best_t >= self.mission.sim.stall_stop_s and not escape_left

    def tracking_error(
        self,
        params: ControlParams,
        q: np.ndarray,
        now: float,
        neighbours: Mapping[str, StateMsg],
    ) -> float | None:
        """Follower: how far from its slot behind the leader's fresh state; None without one."""
        lead_id = self.lead_id
        lead = neighbours.get(lead_id)
        if lead is None or self.age(lead_id, now) > self.max_age_s:
            return None
        q_l, _ = extrapolate(lead, now - self.clocks.correction(lead_id))
        return float(np.linalg.norm(q - (q_l + params.offsets_m[self.index])))

    # -- start-up -----------------------------------------------------------------------

    def gate(self, bus: BusState, now: float, broker: str) -> tuple[bool, str, str | None]:
        """The arming gate on this vehicle's view of the bus: (open, what it waits for, why
        the swarm's start-up is over). Open once the bus is up and every vehicle of the
        mission is online with a fresh status, healthy and on this mission's digest, and the
        state of every vehicle this one flies on has come in. A digest mismatch, or a vehicle
        seen online in this run that ended its mission or went away, ends the start-up."""
        if not bus.connected:
            return False, f"swarm bus not connected (broker {broker})", None
        waiting: list[str] = []
        for vid in self.ids:
            if vid == self.id:
                continue
            su = bus.statuses.get(vid)
            seen = vid in self.seen_online
            if su is not None and su.digest and su.digest != self.digest:
                return (
                    False,
                    "",
                    (
                        f"{vid} flies mission digest {su.digest}, {self.id} {self.digest} "
                        f"({self.mission.name}): not the same mission file"
                    ),
                )
            if seen and su is not None and (su.phase in ENDED_PHASES or vid in self.lost):
                why = su.detail or su.phase
                root = _CHAINED.match(why)
                if root is not None:  # it ended for a third vehicle: name that one, as it did
                    return False, "", root[1]
                return False, "", f"{vid} ended its start-up ({why})"
            if su is None or not su.online:
                waiting.append(f"{vid} offline")
            elif not su.digest:
                waiting.append(f"{vid} has sent no mission digest")
            elif not su.healthy:
                waiting.append(f"{vid} not healthy ({su.phase})")
            elif su.t_s is None or abs(now - su.t_s) >= 5.0:
                waiting.append(f"{vid}'s status is stale")
            elif vid in self.sources and vid not in bus.neighbours:
                waiting.append(f"no state from {vid}")
        return not waiting, ", ".join(waiting), None

    def preflight(
        self,
        q: np.ndarray,
        now: float,
        armed: bool,
        neighbours: Mapping[str, StateMsg],
        h_acc_m: float | None = None,
    ) -> str | None:
        """Why this vehicle must not arm: too far from its start, or too close to another.
        The start check allows tolerances.start_m plus START_H_ACC_FACTOR times the GPS's own
        horizontal accuracy (``h_acc_m``, GPS_RAW_INT h_acc) when it reports one: a receiver
        that says it is good to 2 m cannot place a vehicle on its start to 3 m."""
        if armed:
            return None  # a pilot armed it (--no-arm): not ours to refuse
        start, tol = self.start_m, self.tol.start_m
        slack = START_H_ACC_FACTOR * h_acc_m if h_acc_m is not None and h_acc_m > 0 else 0.0
        d = float(np.linalg.norm(q[:2] - start[:2]))
        if d > tol + slack:
            allowed = f"{tol:g} m" if slack == 0.0 else (
                f"{tol:g} m + {START_H_ACC_FACTOR:g} x the GPS's {h_acc_m:.1f} m accuracy"
            )  # fmt: skip
            return (
                f"{d:.1f} m from its start position ({start[0]:g}, {start[1]:g}) "
                f"of the mission (tolerances.start_m {allowed}): not arming"
            )
        sep = self.mission.limits.min_separation_m
        for vid, st in neighbours.items():
            r = float(np.linalg.norm(np.asarray(st.q_m) - q))
            if r < sep and self.age(vid, now) < 5.0:
                return (
                    f"{r:.2f} m from {vid} on the ground (limits.min_separation_m {sep:g} m): "
                    "not arming"
                )
        return None

    # -- silent neighbours --------------------------------------------------------------

    def silent_balls(
        self, bus: BusState, now: float, params: ControlParams, autopilot: str
    ) -> Balls | None:
        """Neighbours that flew and went silent, as balls moving along what their autopilot
        does without setpoints (fly/lost.py, the same ``autopilot`` as ours assumed) and
        growing with the state's age."""
        if not bus.connected:
            return None  # our own outage: everyone is silent, nobody is known to be lost
        ages = {vid: self.age(vid, now) for vid in bus.neighbours}
        silent = {vid for vid, age in ages.items() if age > self.max_age_s}
        if len(ages) > 1 and len(silent) == len(ages) and not silent <= self.lost:
            return None  # all silent at once: more likely our link than all of them
        centers, radii = [], []
        for vid, st in bus.neighbours.items():
            if vid not in silent or st.phase not in AIRBORNE_PHASES:
                continue
            track = self.lost_tracks.get(vid)
            if track is None or track[0] != st.seq:
                model = CoastModel.for_autopilot(autopilot, params.a_max_m_s2, params.v_max_m_s)
                home = self.mission.vehicles[self.ids.index(vid)].start_m
                track = (
                    st.seq,
                    predict(
                        np.asarray(st.q_m, dtype=float),
                        np.asarray(st.v_m_s, dtype=float),
                        None if st.a_m_s2 is None else np.asarray(st.a_m_s2, dtype=float),
                        model,
                        params.v_max_m_s,
                        home_m=np.asarray(home, dtype=float),
                    ),
                )
                self.lost_tracks[vid] = track
            # where it is and where it will be over the next LOST_LOOKAHEAD_S: a vehicle
            # that turns back (PX4's RTL) comes head-on, faster than a ball that is only
            # where it is now can push anyone aside (SITL: F2 once came within 1.9 m)
            for ahead in LOST_LOOKAHEAD_S:
                centre, radius = lost_ball(
                    track[1],
                    min(ages[vid], 1e3) + ahead,
                    vehicle_radius_m=self.mission.limits.vehicle_radius_m,
                    growth_m_s=self.lost_growth_m_s,
                    radius_max_m=self.lost_radius_max_m,
                )
                centers.append(centre)
                radii.append(radius)
        if not centers:
            return None
        return np.asarray(centers), np.round(np.asarray(radii), 1)
