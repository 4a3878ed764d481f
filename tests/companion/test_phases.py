"""The phase machine: the happy path for leader and follower, and every failure's outcome."""

from __future__ import annotations

from dataclasses import replace

from companion.fly.phases import Observation, Phase, PhaseMachine


def flying(t: float, **kw: object) -> Observation:
    base = Observation(
        t_s=t, connected=True, healthy=True, armed=True, at_altitude=True, offboard_mode=True,
        streaming_since_s=0.0,
    )  # fmt: skip
    return replace(base, **kw)  # type: ignore[arg-type]


def drive_to_wait_swarm(m: PhaseMachine) -> None:
    assert m.update(Observation(t_s=0.0)) is None
    assert m.phase is Phase.CONNECT
    m.update(Observation(t_s=0.1, connected=True))
    assert m.phase is Phase.HEALTHY
    assert m.update(Observation(t_s=0.2, connected=True, healthy=True)) is None
    assert m.phase is Phase.GATE, "healthy: waits in the arming gate"
    assert m.update(Observation(t_s=0.3, connected=True, healthy=True, gate_open=True)) == (
        "arm_takeoff"
    )
    assert m.phase is Phase.TAKEOFF
    m.update(Observation(t_s=5.0, connected=True, healthy=True, armed=True, at_altitude=True))
    assert m.phase is Phase.TAKEOFF, "waits for the takeoff action to complete"
    m.update(
        Observation(t_s=5.1, connected=True, healthy=True, armed=True, at_altitude=True,
                    action_done="arm_takeoff")
    )  # fmt: skip
    assert m.phase is Phase.OFFBOARD
    assert m.update(flying(5.2, offboard_mode=False, streaming_since_s=None)) is None
    assert m.update(flying(6.5, offboard_mode=False, streaming_since_s=5.2)) == "enter_offboard"
    m.update(flying(6.6, action_done="enter_offboard"))
    assert m.phase is Phase.WAIT_SWARM


def test_leader_happy_path_ends_in_hold_success() -> None:
    m = PhaseMachine(is_leader=True, on_arrival="hold")
    drive_to_wait_swarm(m)
    m.update(flying(7.0, swarm_ready=True))
    assert m.phase is Phase.ASSEMBLE
    m.update(flying(8.0, in_slot=True, followers_ready=False))
    assert m.phase is Phase.ASSEMBLE, "the leader waits for every follower"
    m.update(flying(9.0, in_slot=True, followers_ready=True))
    assert m.phase is Phase.GO
    m.update(flying(30.0, arrived=True))
    assert m.phase is Phase.ARRIVED and m.success
    assert m.update(flying(30.5)) is None, "lingers so the followers hear 'arrived'"
    assert m.update(flying(31.1)) == "hold"
    m.update(flying(32.0, action_done="hold"))
    assert m.phase is Phase.DONE and m.outcome == "success"


def test_follower_follows_the_leader_phases_and_lands_on_arrival() -> None:
    m = PhaseMachine(is_leader=False, on_arrival="land")
    drive_to_wait_swarm(m)
    m.update(flying(7.0, swarm_ready=True))
    m.update(flying(8.0, in_slot=True))
    assert m.phase is Phase.READY
    m.update(flying(9.0, leader_phase="go"))
    assert m.phase is Phase.GO
    m.update(flying(40.0, leader_phase="go", leader_success=True))
    assert m.phase is Phase.ARRIVED
    assert m.update(flying(40.5)) is None, "in place a moment longer (arrived_linger_s)"
    assert m.update(flying(41.1)) == "land"
    m.update(flying(45.0, action_done="land", landed=False))
    assert m.phase is Phase.LAND
    m.update(flying(50.0, landed=True, armed=False))
    assert m.phase is Phase.DONE and m.success


def test_refused_arm_on_the_ground_fails_without_flying() -> None:
    m = PhaseMachine(is_leader=True, on_arrival="hold")
    m.update(Observation(t_s=0.0, connected=True))
    m.update(Observation(t_s=0.1, connected=True, healthy=True))
    assert m.update(Observation(t_s=0.2, connected=True, healthy=True, gate_open=True)) == (
        "arm_takeoff"
    )
    out = m.update(
        Observation(t_s=0.5, connected=True, healthy=True,
                    action_failed=("arm_takeoff", "MAV_CMD_COMPONENT_ARM_DISARM refused: DENIED (2)"))
    )  # fmt: skip
    assert out is None
    assert m.phase is Phase.FAILED and not m.success
    assert m.outcome is not None and "DENIED" in m.outcome


def test_refused_offboard_lands_a_start_up_in_the_air() -> None:
    m = PhaseMachine(is_leader=False, on_arrival="hold")
    drive_to_wait_swarm(m)
    m2 = PhaseMachine(is_leader=False, on_arrival="hold")
    m2.update(Observation(t_s=0.0, connected=True))
    m2.update(Observation(t_s=0.1, connected=True, healthy=True, gate_open=True))
    m2.update(flying(3.0, action_done="arm_takeoff", offboard_mode=False, streaming_since_s=None))
    assert m2.phase is Phase.OFFBOARD
    assert m2.update(flying(5.0, offboard_mode=False)) == "enter_offboard"
    out = m2.update(flying(5.2, offboard_mode=False, action_failed=("enter_offboard", "DENIED")))
    assert out == "land" and m2.phase is Phase.LAND and not m2.success


def test_timeouts_and_swarm_commands_have_defined_outcomes() -> None:
    m = PhaseMachine(is_leader=True, on_arrival="hold")
    drive_to_wait_swarm(m)
    assert m.update(flying(6.6 + 61.0)) == "land", "a start-up that fails in the air lands"
    assert m.outcome == "swarm not ready in time"
    m = PhaseMachine(is_leader=True, on_arrival="hold")
    drive_to_wait_swarm(m)
    assert m.update(flying(7.0, command="abort")) == "land"
    m = PhaseMachine(is_leader=True, on_arrival="hold")
    drive_to_wait_swarm(m)
    m.update(flying(7.0, swarm_ready=True))
    m.update(flying(8.0, in_slot=True, followers_ready=True))
    assert m.update(flying(20.0, stalled=True)) == "hold"
    assert m.outcome is not None and "stalled" in m.outcome
    m = PhaseMachine(is_leader=False, on_arrival="hold")
    m.update(Observation(t_s=0.0))
    assert m.update(Observation(t_s=31.0)) is None
    assert m.phase is Phase.FAILED, "no autopilot: nothing to fly, fail on the ground"


def test_follower_holds_when_the_leader_is_lost_or_ends_early() -> None:
    m = PhaseMachine(is_leader=False, on_arrival="hold")
    drive_to_wait_swarm(m)
    m.update(flying(7.0, swarm_ready=True))
    m.update(flying(8.0, leader_phase="go"))
    assert m.update(flying(9.0, leader_lost=True)) == "hold"
    m = PhaseMachine(is_leader=False, on_arrival="hold")
    drive_to_wait_swarm(m)
    m.update(flying(7.0, swarm_ready=True))
    m.update(flying(8.0, leader_phase="go"))
    assert m.update(flying(9.0, leader_phase="land")) == "land"


def test_no_arm_waits_for_the_operator() -> None:
    m = PhaseMachine(is_leader=True, on_arrival="hold", no_arm=True)
    m.update(Observation(t_s=0.0, connected=True))
    assert m.update(Observation(t_s=0.1, connected=True, healthy=True)) is None
    assert m.phase is Phase.OPERATOR
    m.update(Observation(t_s=50.0, connected=True, healthy=True, armed=True, at_altitude=True))
    assert m.phase is Phase.OFFBOARD


def leader_in_go() -> PhaseMachine:
    m = PhaseMachine(is_leader=True, on_arrival="hold")
    drive_to_wait_swarm(m)
    m.update(flying(7.0, swarm_ready=True))
    m.update(flying(8.0, in_slot=True, followers_ready=True))
    assert m.phase is Phase.GO
    return m


def test_swarm_hold_pauses_and_resume_returns_to_the_phase_it_left() -> None:
    m = leader_in_go()
    assert m.update(flying(10.0, command="hold")) is None, "stops under the law first"
    assert m.phase is Phase.PAUSED and not m.finished and m.outcome is None
    assert m.stopping == "hold"
    assert m.update(flying(10.2, stopped=True)) == "hold", "stopped: the autopilot takes over"
    m.update(flying(10.5, offboard_mode=False, action_done="hold"))
    assert m.update(flying(11.0, offboard_mode=False, command="hold")) is None, "already paused"
    assert m.phase is Phase.PAUSED
    assert m.update(flying(100.0, offboard_mode=False)) is None, "waits for the operator"
    assert m.update(flying(101.0, offboard_mode=False, command="resume")) is None
    assert m.phase is Phase.OFFBOARD, "streams setpoints again before asking for the mode"
    out = m.update(flying(102.5, offboard_mode=False, streaming_since_s=101.1))
    assert out == "enter_offboard"
    m.update(flying(102.6, action_done="enter_offboard"))
    assert m.phase is Phase.GO, "back to the mission where it paused, not to assembly"
    m.update(flying(130.0, arrived=True))
    assert m.phase is Phase.ARRIVED and m.success


def test_resume_without_a_pause_is_ignored_and_land_ends_a_pause() -> None:
    m = leader_in_go()
    assert m.update(flying(10.0, command="resume")) is None
    assert m.phase is Phase.GO
    m.update(flying(11.0, command="hold"))
    assert m.update(flying(11.2, stopped=True)) == "hold"
    m.update(flying(11.5, offboard_mode=False, action_done="hold"))
    assert m.update(flying(12.0, offboard_mode=False, command="land")) == "land"
    assert m.phase is Phase.LAND and m.outcome == "swarm command land"


def test_a_swarm_hold_or_land_under_the_law_stops_first_then_hands_over() -> None:
    """Each autopilot brakes on its own from its own speed: vehicles that were closing would
    go on closing. So a vehicle flying the law stops under it first (mode stop), and the
    autopilot's hold or landing starts once it is slow, or after stop_s whatever it does."""
    m = leader_in_go()
    assert m.update(flying(10.0, command="hold")) is None
    assert m.update(flying(12.0)) is None and m.stopping == "hold", "still moving"
    assert m.update(flying(10.0 + m.timeouts.stop_s + 0.1)) == "hold", "stop_s is a bound"
    assert m.stopping is None and m.pending == "hold"

    m = leader_in_go()
    assert m.update(flying(10.0, command="hold")) is None
    assert m.update(flying(10.5, command="resume")) is None, "resumed while stopping"
    assert m.phase is Phase.OFFBOARD and m.stopping is None
    m.update(flying(10.6))
    assert m.phase is Phase.GO, "it never left offboard: straight back to the mission"

    m = leader_in_go()
    assert m.update(flying(10.0, command="land")) is None
    assert m.phase is Phase.LAND and m.outcome == "swarm command land"
    assert m.update(flying(11.0, command="hold")) is None, "a landing is not paused"
    assert m.update(flying(11.5, stopped=True)) == "land"
    m.update(flying(40.0, armed=False, offboard_mode=False, landed=True, action_done="land"))
    assert m.phase is Phase.DONE and not m.success

    m = leader_in_go()
    assert m.update(flying(10.0, command="hold")) is None
    assert m.update(flying(10.5, command="land")) is None, "a land while stopping: still stops"
    assert m.phase is Phase.LAND and m.stopping == "land"
    assert m.update(flying(10.6, offboard_mode=False)) == "land", "out of offboard: at once"

    m = PhaseMachine(is_leader=False, on_arrival="hold")
    drive_to_wait_swarm(m)
    m.update(flying(7.0, swarm_ready=True))
    m.update(flying(8.0, leader_phase="go"))
    out = m.update(flying(9.0, leader_phase="go", command="land", command_to_all=False))
    assert out == "land", "a follower told alone: the others fly on and avoid it"

    m = PhaseMachine(is_leader=True, on_arrival="hold")
    drive_to_wait_swarm(m)  # holding its start point, not flying the law: at once
    assert m.update(flying(7.0, command="hold")) == "hold" and m.stopping is None


def test_a_pause_that_lasts_too_long_ends_in_the_hold() -> None:
    m = leader_in_go()
    m.update(flying(10.0, command="hold"))
    m.update(flying(10.2, stopped=True))
    m.update(flying(10.5, offboard_mode=False, action_done="hold"))
    m.update(flying(10.5 + m.timeouts.paused_s + 1.0, offboard_mode=False))
    assert m.phase is Phase.DONE and not m.success
    assert m.outcome is not None and "paused too long" in m.outcome


def test_swarm_rtl_returns_to_launch_and_ends_when_landed() -> None:
    m = leader_in_go()
    assert m.update(flying(10.0, command="rtl")) == "rtl"
    assert m.phase is Phase.RTL and m.outcome == "swarm command rtl"
    assert m.update(flying(11.0, offboard_mode=False, command="hold")) is None, "rtl goes on"
    m.update(flying(12.0, offboard_mode=False, action_done="rtl"))
    assert m.phase is Phase.RTL
    m.update(flying(60.0, armed=False, offboard_mode=False, landed=True))
    assert m.phase is Phase.DONE and not m.success


def test_a_follower_holds_when_its_leader_returns_to_launch() -> None:
    m = PhaseMachine(is_leader=False, on_arrival="hold")
    drive_to_wait_swarm(m)
    m.update(flying(7.0, swarm_ready=True))
    m.update(flying(8.0, leader_phase="go"))
    assert m.update(flying(9.0, leader_phase="paused")) is None, "a paused leader is waited for"
    assert m.update(flying(10.0, leader_phase="rtl")) == "hold"
