"""Whole companions flown in-process: the real runtime over the shipped fakes (companion.testing:
FakeVehicleLink, InMemoryBus, VirtualClock), no sockets, no broker, no wall clock. Each test
is a mission from start-up on, in virtual time: a phase sequence, a lost leader, a take-off
whose ACK is lost, a refused command, a hold that supersedes a running action, a hold in
flight that stops under the law before the autopilot takes over (and one interrupted while
stopping), a NaN sample, a killed follower."""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Callable, Coroutine
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.fly.frames import VehicleFrame
from companion.fly.merge import read_events
from companion.mavlink.types import GeoPoint
from companion.mission import Mission, load_mission
from companion.security.config import SecurityOptions
from companion.testing import InProcessSwarm, VirtualClock, start_origin, wait_until
from companion.testing.vehicle import MAV_RESULT_DENIED

pytestmark = pytest.mark.timeout(30)

TINY = """\
schema_version: 1
name: tiny
description: A short hop in a line abreast, for in-process tests.
origin: {{lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}}
vehicles:
  - {{id: L, start_m: [0.0, 0.0, 5.0]}}
  - {{id: F1, start_m: [-5.0, 0.0, 5.0]}}
{more_vehicles}leader: L
target_m: [15.0, 0.0, 5.0]
on_arrival: hold
formation:
  heading: start_to_target
  slots:
    - {{vehicle: F1, distance_m: 5.0, bearing_deg: 0.0}}
{more_slots}graph: {{kind: complete}}
gains: {{k_a: 10.0, k_t: 1.0, k_r: 500.0, k_e: 0.5, k_d: 1.5, p_o_m: 12.0, eta: 0.3, d_star_m: 5.0}}
limits:
  v_max_m_s: 5.0
  a_max_m_s2: 4.0
  climb_m_s: 2.0
  descent_m_s: 1.5
  min_separation_m: 2.0
  vehicle_radius_m: 0.5
escape: {{method: none}}
tolerances: {{goal_radius_m: 1.0, goal_speed_m_s: 0.5, slot_tolerance_m: 0.5, settle_s: 1.0}}
sim: {{dt_s: 0.01, t_max_s: 60.0}}
"""
F2 = "  - {id: F2, start_m: [-5.0, -5.0, 5.0]}\n"
F2_SLOT = "    - {vehicle: F2, offset_m: [-5.0, -5.0, 0.0]}\n"
FULL = ["connect", "healthy", "gate", "takeoff", "offboard", "wait_swarm", "assemble"]


def tiny(tmp_path: Path, *, three: bool = False) -> Mission:
    path = tmp_path / "tiny.yaml"
    path.write_text(
        TINY.format(more_vehicles=F2 if three else "", more_slots=F2_SLOT if three else "")
    )
    return load_mission(path)


def swarm(mission: Mission, clock: VirtualClock, **cfg: Any) -> InProcessSwarm:
    return InProcessSwarm(
        mission,
        clock=clock.time,
        security=SecurityOptions(insecure=True),
        rate_hz=10.0,
        link_options={"telemetry_hz": 20.0},
        **cfg,
    )


def fly(
    clock: VirtualClock,
    sw: InProcessSwarm,
    beside: Callable[[], Coroutine[Any, Any, None]] | None = None,
) -> dict[str, int]:
    """Run the swarm (and ``beside``, a test's own task turning knobs) to its end."""

    async def main() -> dict[str, int]:
        async with asyncio.TaskGroup() as tg:
            run = tg.create_task(sw.run())
            if beside is not None:
                tg.create_task(beside())
        return run.result()

    return clock.run(main())


def mission_position(mission: Mission, sw: InProcessSwarm, vid: str) -> np.ndarray:
    o = mission.origin
    frame = VehicleFrame.between(
        start_origin(mission, vid), GeoPoint(o.lat_deg, o.lon_deg, o.alt_m)
    )
    return frame.position_to_mission(sw.links[vid].vehicle.pos_ned_m)


def flown(sw: InProcessSwarm, vid: str) -> list[tuple[str, object]]:
    """The vehicle commands (not parameters) the fake autopilot carried out, in order."""
    return [
        (c.name, c.arg)
        for c in sw.links[vid].commands
        if c.name in ("arm", "takeoff", "mode") and c.fate in ("accepted", "ack_lost")
    ]


async def in_go_at_speed(sw: InProcessSwarm) -> None:
    """Until the leader is in go and faster than 2 m/s."""
    lead = sw.companions["L"]
    await wait_until(lambda: lead.machine.phase.value == "go", 60.0, "go")
    await wait_until(
        lambda: float(np.linalg.norm(sw.links["L"].vehicle.vel_ned_m_s)) > 2.0, 20.0, "fast"
    )


def all_finite(sw: InProcessSwarm) -> bool:
    return all(
        math.isfinite(x)
        for link in sw.links.values()
        for s in link.setpoints
        for x in (*s.vel_ned_m_s, *s.acc_ned_m_s2)
    )


def test_three_vehicles_fly_from_start_up_to_arrival(tmp_path: Path) -> None:
    m = tiny(tmp_path, three=True)
    clock = VirtualClock()
    sw = swarm(m, clock)
    assert fly(clock, sw) == {"L": 0, "F1": 0, "F2": 0}
    assert sw.phases("L") == [*FULL, "go", "arrived", "hold", "done"]
    for vid in ("F1", "F2"):
        assert sw.phases(vid) == [*FULL, "ready", "go", "arrived", "hold", "done"], vid
        assert sw.companions[vid].machine.outcome == "success"
    for vid in ("L", "F1", "F2"):
        assert flown(sw, vid) == [
            ("arm", None),
            ("takeoff", pytest.approx(5.0)),
            ("mode", "OFFBOARD"),
            ("mode", "AUTO.LOITER"),
        ], vid
        assert len(sw.links[vid].setpoints) > 50, "a setpoint stream, in offboard"
    assert all_finite(sw)
    lead = mission_position(m, sw, "L")
    assert np.linalg.norm(lead - np.array(m.target_m)) < 1.5, lead
    f1 = mission_position(m, sw, "F1")
    assert np.linalg.norm(f1 - (lead + [-5.0, 0.0, 0.0])) < 1.5, f1
    assert clock.time() < 30.0, "a short hop, in virtual seconds"


def test_a_leader_whose_link_goes_silent_is_lost_and_its_follower_holds(tmp_path: Path) -> None:
    m = tiny(tmp_path)
    clock = VirtualClock()
    sw = swarm(m, clock)
    lead, follower = sw.companions["L"], sw.companions["F1"]
    went_silent: list[float] = []

    async def silence_the_leader() -> None:
        await wait_until(lambda: lead.machine.phase.value == "go", 60.0, "the leader's go")
        await asyncio.sleep(1.0)
        went_silent.append(clock.time())
        sw.links["L"].go_silent()

    assert fly(clock, sw, silence_the_leader) == {"L": 1, "F1": 1}
    # the leader's companion names the silence, tries to hold the vehicle and says it exited
    retained = sw.bus.status("tiny", "L")
    assert retained is not None and not retained.online
    assert retained.detail == "exited: error: no LOCAL_POSITION_NED from fake://L within 5 s"
    holds = sw.links["L"].seen("mode")[-3:]
    assert [(c.arg, c.fate) for c in holds] == [("AUTO.LOITER", "lost")] * 3
    # its follower counts it lost and holds where it is, well before its go timeout
    assert sw.phases("F1")[-3:] == ["go", "hold", "done"]
    assert follower.machine.outcome == "leader lost: holding"
    assert follower.view.lost == {"L"}
    assert flown(sw, "F1")[-1] == ("mode", "AUTO.LOITER")
    held_at = sw.links["F1"].seen("mode")[-1].t_s
    # 5 s without telemetry, 3 s of unanswered holds, then lost_grace_s (2 s)
    assert 9.0 <= held_at - went_silent[0] <= 12.0


def test_a_take_off_whose_ack_is_lost_is_judged_by_the_climb(tmp_path: Path) -> None:
    m = tiny(tmp_path)
    clock = VirtualClock()
    sw = swarm(m, clock)
    for link in sw.links.values():
        link.drop_ack("takeoff")
    assert fly(clock, sw) == {"L": 0, "F1": 0}
    for vid, link in sw.links.items():
        assert [c.fate for c in link.seen("takeoff")] == ["ack_lost"], "sent once, not again"
        assert link.counters()["judged_by_state"] >= 1
        assert sw.phases(vid)[3:5] == ["takeoff", "offboard"]
        assert sw.companions[vid].machine.outcome == "success"


def test_a_refused_arm_fails_with_the_mavlink_result_and_nobody_flies(tmp_path: Path) -> None:
    m = tiny(tmp_path)
    clock = VirtualClock()
    sw = swarm(m, clock)
    sw.links["F1"].refuse("arm", MAV_RESULT_DENIED)
    assert fly(clock, sw) == {"L": 1, "F1": 1}
    f1 = sw.companions["F1"].machine
    assert f1.outcome == (
        "arm_takeoff failed: MAV_CMD_COMPONENT_ARM_DISARM refused by fake://F1: "
        "MAV_RESULT_DENIED (2)"
    )
    assert sw.phases("F1")[-2:] == ["takeoff", "failed"]
    assert sw.links["F1"].seen("takeoff") == [] and not sw.links["F1"].vehicle.armed
    # all or nothing: the leader, armed and on its way up, lands
    assert sw.phases("L")[-2:] == ["land", "done"]
    outcome = sw.companions["L"].machine.outcome
    assert outcome is not None and outcome.startswith("refused to start: F1 ended its start-up")
    assert flown(sw, "L")[-1] == ("mode", "AUTO.LAND")
    assert not sw.links["L"].vehicle.armed, "landed and disarmed"


def test_a_swarm_hold_supersedes_a_take_off_still_retrying(tmp_path: Path) -> None:
    m = tiny(tmp_path)
    clock = VirtualClock()
    sw = swarm(m, clock, log_dir=tmp_path / "logs")
    for link in sw.links.values():
        link.drop_command("takeoff", times=None)  # never arrives: the link retries
    sent_at: list[float] = []

    async def hold_while_taking_off() -> None:
        await wait_until(
            lambda: all(link.seen("takeoff") for link in sw.links.values()), 30.0, "take-offs"
        )
        sent_at.append(clock.time())
        sw.bus.command("tiny", "hold")

    assert fly(clock, sw, hold_while_taking_off) == {"L": 1, "F1": 1}
    for vid, link in sw.links.items():
        takeoffs = link.seen("takeoff")
        assert 1 <= len(takeoffs) < link.retries + 1, "its retries were cancelled"
        assert all(c.t_s <= sent_at[0] for c in takeoffs)
        hold = link.seen("mode")[-1]
        assert (hold.arg, hold.fate) == ("AUTO.LOITER", "accepted") and hold.t_s >= sent_at[0]
        assert sw.phases(vid)[-3:] == ["takeoff", "hold", "done"]
        assert sw.companions[vid].machine.outcome == "swarm command hold"
        events = [e["event"] for e in read_events(tmp_path / "logs" / vid)]
        assert "action_superseded" in events
        assert events.index("action_superseded") < events.index("action_done")


def test_a_nan_sample_is_dropped_and_counted_and_no_nan_setpoint_is_sent(tmp_path: Path) -> None:
    m = tiny(tmp_path)
    clock = VirtualClock()
    sw = swarm(m, clock)

    async def nan_in_flight() -> None:
        await wait_until(
            lambda: sw.companions["F1"].machine.phase.value == "go", 60.0, "the follower's go"
        )
        for link in sw.links.values():
            link.inject_nan(3)

    assert fly(clock, sw, nan_in_flight) == {"L": 0, "F1": 0}
    for vid, comp in sw.companions.items():
        assert sw.links[vid].counters()["nan_samples"] == 3
        assert comp.nonfinite_telemetry == 3
        assert comp.counters()["nonfinite_telemetry"] == 3
        assert comp.nonfinite_setpoints == 0
        assert comp.machine.outcome == "success"
    assert all_finite(sw), "no NaN setpoint ever reached the autopilot"


def test_a_killed_follower_is_lost_and_the_others_arrive_without_it(tmp_path: Path) -> None:
    m = tiny(tmp_path, three=True)
    clock = VirtualClock()
    sw = swarm(m, clock)

    async def kill_f2() -> None:
        await wait_until(lambda: sw.companions["F2"].machine.phase.value == "go", 60.0, "F2's go")
        sw.bus.kill("F2")  # its broker connection dies: the broker publishes its will
        sw.links["F2"].go_silent()

    rc = fly(clock, sw, kill_f2)
    assert rc["L"] == 0 and rc["F1"] == 0 and rc["F2"] == 1
    for vid in ("L", "F1"):
        assert sw.companions[vid].view.lost == {"F2"}, vid
        assert sw.companions[vid].machine.outcome == "success", vid
    retained = sw.bus.status("tiny", "F2")
    assert retained is not None and retained.detail == "lost", "the will, not a final status"
    lead = mission_position(m, sw, "L")
    assert np.linalg.norm(lead - np.array(m.target_m)) < 1.5, lead


def test_a_swarm_hold_in_flight_stops_under_the_law_then_the_autopilots_hold(
    tmp_path: Path,
) -> None:
    """hold in go: every vehicle keeps streaming (mode stop) until it is slow, and only then
    asks for AUTO.LOITER; resume takes them on to the target."""
    m = tiny(tmp_path, three=True)
    clock = VirtualClock()
    sw = swarm(m, clock, log_dir=tmp_path / "logs")
    speeds: dict[str, float] = {}

    async def hold_then_resume() -> None:
        await in_go_at_speed(sw)
        sw.bus.command("tiny", "hold")
        for vid, link in sw.links.items():
            await wait_until(lambda link=link: bool(link.seen("mode")[1:]), 20.0, f"{vid} hold")
            speeds[vid] = float(np.linalg.norm(link.vehicle.vel_ned_m_s))
        sw.bus.command("tiny", "resume")

    assert fly(clock, sw, hold_then_resume) == {"L": 0, "F1": 0, "F2": 0}
    for vid, link in sw.links.items():
        modes = [c.arg for c in link.seen("mode")]
        assert modes[:2] == ["OFFBOARD", "AUTO.LOITER"], (vid, modes)
        assert speeds[vid] <= m.tolerances.goal_speed_m_s + 0.1, (vid, speeds)
        stop = next(e for e in read_events(tmp_path / "logs" / vid) if e["event"] == "stopped")
        assert stop["stopped"] and stop["then"] == "hold", stop
        assert sw.phases(vid)[-6:] == ["paused", "offboard", "go", "arrived", "hold", "done"]


def test_interrupted_while_stopping_for_a_hold_the_autopilot_still_holds(tmp_path: Path) -> None:
    """Ctrl-C (the companion's task cancelled) during the stop under the law: the hold that was
    not yet handed over is handed now, not left to the autopilot's offboard-loss failsafe."""
    m = tiny(tmp_path)
    clock = VirtualClock()
    sw = swarm(m, clock)

    async def main() -> dict[str, int]:
        run = asyncio.create_task(sw.run())
        lead = sw.companions["L"]
        await in_go_at_speed(sw)
        sw.bus.command("tiny", "hold")
        await wait_until(lambda: lead.machine.stopping == "hold", 5.0, "stopping")
        for vid, c in sw.companions.items():
            assert c.machine.stopping == "hold" and not sw.links[vid].seen("mode")[1:], vid
        run.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await run
        return {vid: len(link.seen("mode")) for vid, link in sw.links.items()}

    clock.run(main())
    for vid, link in sw.links.items():
        assert [c.arg for c in link.seen("mode")][:2] == ["OFFBOARD", "AUTO.LOITER"], vid


def test_an_interrupt_in_flight_stops_under_the_law_then_holds_and_exits_130(
    tmp_path: Path,
) -> None:
    """Ctrl-C in go (each companion's first signal, as `iapf run` sends it): every vehicle
    stops under the law before it asks for AUTO.LOITER, then its companion exits 130 with the
    logs saying so; a second signal is for the caller (it cancels: hold at once)."""
    m = tiny(tmp_path, three=True)
    clock = VirtualClock()
    sw = swarm(m, clock, log_dir=tmp_path / "logs")
    speeds: dict[str, float] = {}

    async def interrupt() -> None:
        lead = sw.companions["L"]
        await in_go_at_speed(sw)
        for c in sw.companions.values():
            assert c.interrupt()
        assert not lead.interrupt()  # the second one: the caller cancels
        for vid, link in sw.links.items():
            await wait_until(lambda link=link: bool(link.seen("mode")[1:]), 20.0, f"{vid} hold")
            speeds[vid] = float(np.linalg.norm(link.vehicle.vel_ned_m_s))

    assert fly(clock, sw, interrupt) == {"L": 130, "F1": 130, "F2": 130}
    for vid, link in sw.links.items():
        assert [c.arg for c in link.seen("mode")] == ["OFFBOARD", "AUTO.LOITER"], vid
        assert speeds[vid] <= m.tolerances.goal_speed_m_s + 0.1, (vid, speeds)
        events = read_events(tmp_path / "logs" / vid)
        stop = next(e for e in events if e["event"] == "safe_stop")
        assert stop["why"] == "interrupted" and stop["under_law"] and stop["action"] == "hold"
        assert next(e for e in events if e["event"] == "stopped")["then"] == "hold"
        assert events[-1]["event"] == "end" and events[-1]["outcome"] == "interrupted", vid
