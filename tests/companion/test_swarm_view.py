"""The swarm view (companion/fly/swarm_view.py) on its own: statuses and states in, verdicts out,
every time a parameter (no bus, no clock)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.core.params import control_params
from companion.fly.clocks import ClockOffsets
from companion.fly.swarm_view import LOST_LOOKAHEAD_S, SwarmView
from companion.mission import load_mission
from companion.swarm.codec import StateMsg, StatusMsg

DEMO = Path(__file__).resolve().parents[2] / "missions" / "demo.yaml"
MISSION = load_mission(DEMO)


@dataclass
class Bus:
    connected: bool = True
    statuses: dict[str, StatusMsg] = field(default_factory=dict)
    neighbours: dict[str, StateMsg] = field(default_factory=dict)


def view(vid: str = "F1") -> SwarmView:
    return SwarmView(
        MISSION,
        vid,
        digest="d",
        sources={"L", "F2"},
        clocks=ClockOffsets(),
        lost_grace_s=2.0,
        neighbour_max_age_s=1.0,
    )


def state(vid: str, phase: str, seq: int = 1, t: float = 100.0) -> StateMsg:
    return StateMsg(vid, seq, t, (0.0, 0.0, 15.0), (0.0, 0.0, 0.0), phase, True, False, None)


def test_an_offline_vehicle_is_lost_after_the_grace_in_vehicle_and_wall_time() -> None:
    v, bus = view(), Bus()
    bus.statuses["L"] = StatusMsg("L", True, "go", 100.0)
    assert v.observe_statuses(bus, 10.0, 100.0, wall_s=0.0) == []
    bus.statuses["L"] = StatusMsg("L", False, "go", None, "lost")
    assert v.observe_statuses(bus, 10.5, 100.5, wall_s=0.5) == []  # offline since here
    assert v.observe_statuses(bus, 12.6, 102.6, wall_s=1.0) == [], "wall time: not yet"
    assert v.observe_statuses(bus, 12.7, 102.7, wall_s=2.6) == [
        ("vehicle_lost", {"vehicle": "L", "detail": "lost"})
    ]
    assert v.leader_lost
    bus.statuses["L"] = StatusMsg("L", True, "go", 103.0)
    assert v.observe_statuses(bus, 13.0, 103.0, wall_s=3.0) == [("vehicle_back", {"vehicle": "L"})]
    assert not v.leader_lost


def test_a_retained_offline_status_of_an_earlier_run_is_never_a_loss() -> None:
    v, bus = view(), Bus()
    bus.statuses["L"] = StatusMsg("L", False, "done", None, "exited: success")
    for k in range(10):
        assert v.observe_statuses(bus, 10.0 + k, 100.0 + k, wall_s=float(k)) == []
    assert not v.lost


def test_the_leader_phase_is_its_fresh_state_and_its_outcome_the_status() -> None:
    v, bus = view(), Bus()
    bus.statuses["L"] = StatusMsg("L", True, "assemble", 100.0)
    assert v.leader(bus, 100.0) == ("assemble", False)
    bus.neighbours["L"] = state("L", "go")
    v.clocks.observe("L", 1, 100.0, 100.0, offset=False)
    assert v.leader(bus, 100.5) == ("go", False), "the state's, while fresh"
    assert v.leader(bus, 101.5) == ("assemble", False), "stale: the status'"
    bus.neighbours["L"] = state("L", "hold", seq=2)
    v.clocks.observe("L", 2, 101.0, 101.5, offset=False)
    assert v.leader(bus, 101.6) == (None, False), "a hold state ahead of its status: wait"
    bus.statuses["L"] = StatusMsg("L", True, "arrived", 101.6, detail="success")
    assert v.leader(bus, 101.7)[1]


def test_arrival_is_every_flag_at_once_and_only_in_go() -> None:
    # each flag is already its vehicle's arrival over the last settle_s (SettleWindow)
    v = view("L")
    settle = MISSION.tolerances.settle_s
    v.in_slot = True
    assert not v.arrived(10.0, True, followers_in_slot=False), "a follower is not in"
    assert v.arrived(10.5, True, followers_in_slot=True)
    assert v.arrived_since == 10.5 - settle, "the window that arrived began settle_s before"
    assert not v.arrived(11.0, False, followers_in_slot=True), "only in go"
    v.in_slot = False
    assert not v.arrived(11.5, True, followers_in_slot=True)


def test_a_followers_in_slot_flag_is_its_fresh_states_and_else_its_statuses() -> None:
    v, bus = view("L"), Bus()
    bus.statuses["F1"] = StatusMsg("F1", True, "go", 100.0, in_slot=False)
    bus.statuses["F2"] = StatusMsg("F2", True, "go", 100.0, in_slot=True)
    assert v.followers(bus.statuses, bus.neighbours, 100.0) == (True, False), "statuses only"
    # F1's state of this step says in slot before its status does (lockstep: in step)
    bus.neighbours["F1"] = dataclasses.replace(state("F1", "go"), in_slot=True)
    v.clocks.observe("F1", 1, 100.0, 100.0, offset=False)
    assert v.followers(bus.statuses, bus.neighbours, 100.1) == (True, True)
    bus.neighbours["F2"] = dataclasses.replace(state("F2", "go"), in_slot=False)
    v.clocks.observe("F2", 1, 100.0, 100.0, offset=False)
    assert v.followers(bus.statuses, bus.neighbours, 100.1) == (True, False), "F2 left its slot"
    assert v.followers(bus.statuses, bus.neighbours, 101.5) == (True, False), "stale: statuses"
    bus.statuses["F1"] = StatusMsg("F1", False, "go", None, "lost")
    assert v.followers(bus.statuses, bus.neighbours, 100.1) == (False, False), "offline"


def test_a_silent_airborne_neighbour_is_a_ball_where_its_autopilot_takes_it() -> None:
    v, bus = view(), Bus()
    p = control_params(MISSION)
    bus.neighbours["L"] = StateMsg(
        "L", 7, 100.0, (10.0, 0.0, 15.0), (3.0, 0.0, 0.0), "go", True, False, None
    )
    bus.neighbours["F2"] = state("F2", "go")
    v.clocks.observe("L", 7, 100.0, 100.0, offset=False)
    v.clocks.observe("F2", 1, 100.0, 100.0, offset=False)
    v.clocks.observe("F2", 2, 100.0, 103.0, offset=False)  # F2 keeps talking
    balls = v.silent_balls(bus, 103.0, p, "px4")
    assert balls is not None
    centres, radii = balls
    assert centres.shape == (len(LOST_LOOKAHEAD_S), 3), "now, and where it will be"
    assert centres[0][0] > 10.0, "coasted on from where it was"
    track = v.lost_tracks["L"][1]
    assert np.allclose(centres, [track.at(3.0 + a) for a in LOST_LOOKAHEAD_S]), "along its track"
    home = np.asarray(MISSION.vehicles[0].start_m)
    assert np.linalg.norm(centres[-1] - home) < np.linalg.norm(centres[0] - home), "RTL: coming back"
    assert radii[0] > MISSION.limits.vehicle_radius_m
    assert (np.diff(radii) >= 0.0).all(), "the further ahead, the less certain"
    bus.connected = False
    assert v.silent_balls(bus, 103.0, p, "px4") is None, "our own outage: nobody is known lost"
    assert np.isfinite(centres).all()


def test_a_start_up_ended_for_a_third_vehicle_names_that_vehicle() -> None:
    """F2 landed because L was lost in its take-off: F1 names L, as F2 did, whichever status
    it saw first, so every vehicle of the swarm reports the same cause."""
    v, bus = view(), Bus()
    for vid in ("L", "F2"):
        bus.statuses[vid] = StatusMsg(vid, True, "takeoff", 100.0)
    v.observe_statuses(bus, 10.0, 100.0, wall_s=0.0)
    bus.statuses["F2"] = StatusMsg(
        "F2", True, "land", 101.0, "refused to start: L ended its start-up (lost)"
    )
    assert v.gate(bus, 101.0, "mqtt://b") == (False, "", "L ended its start-up (lost)")
    bus.statuses["F2"] = StatusMsg("F2", True, "land", 101.0, "refused to start: F2 is 3.2 m off")
    assert v.gate(bus, 101.0, "mqtt://b") == (
        False, "", "F2 ended its start-up (refused to start: F2 is 3.2 m off)"
    )  # fmt: skip
