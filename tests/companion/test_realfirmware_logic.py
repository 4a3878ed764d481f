"""Pure logic the companion needs on real firmware: clock offsets, the reference's limits,
neighbours' references on the bus, silent vehicles as obstacles, arrival that must hold."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from companion.core.params import control_params, with_extra_balls
from companion.fly.clocks import ClockOffsets
from companion.fly.control import Controller, Shaping, World
from companion.fly.merge import flight_stats
from companion.fly.phases import Observation, Phase, PhaseMachine
from companion.mission.loader import parse_mission
from companion.runtime import extrapolate
from companion.swarm.codec import StateMsg, decode_state, encode_state


def _mission() -> dict[str, object]:
    return {
        "schema_version": 1,
        "name": "unit",
        "origin": {"lat_deg": 47.0, "lon_deg": 8.0, "alt_m": 400.0},
        "vehicles": [
            {"id": "L", "start_m": [0.0, 0.0, 10.0]},
            {"id": "F1", "start_m": [-10.0, 0.0, 10.0]},
        ],
        "leader": "L",
        "target_m": [100.0, 0.0, 10.0],
        "formation": {"slots": [{"vehicle": "F1", "offset_m": [-10.0, 0.0, 0.0]}]},
        "limits": {"a_max_m_s2": 6.0, "v_max_m_s": 5.0},
    }


def test_a_neighbour_one_second_behind_is_measured_and_moved_onto_our_clock() -> None:
    clocks = ClockOffsets()
    crossed = []
    for k in range(50):
        now = 1000.0 + 0.1 * k
        # its clock is 1 s behind ours; delivery takes 20-60 ms
        crossed.append(clocks.observe("F1", k, now - 1.0 - 0.02 - 0.04 * (k % 2), now))
    assert abs(clocks.offset("F1") - 1.04) < 0.03
    assert abs(clocks.receipt_age("F1", 1000.0 + 4.9 + 0.3) - 0.3) < 1e-9
    assert clocks.receipt_age("nobody", 0.0) == float("inf")
    assert clocks.correction("F1") == clocks.offset("F1")
    assert crossed.count(True) == 1, "said once, when it became resolvable"
    assert clocks.observe("F1", 49, 0.0, 2000.0) is False, "the same message is not a new sample"


def test_the_offset_is_numpys_quantile_over_the_window() -> None:
    """The sorted window gives numpy.quantile's value exactly (it used to call it per message)."""
    rng = np.random.default_rng(7)
    clocks = ClockOffsets(window_s=2.0)
    window: list[tuple[float, float]] = []
    now = 50.0
    for _ in range(600):
        now += float(rng.exponential(0.04))
        delay = float(rng.choice([0.0, 0.02, 0.3])) + float(rng.normal(0.0, 0.05))
        t_msg = now - delay
        clocks.observe_offset("F1", t_msg, now)
        window = [(t, d) for t, d in [*window, (now, now - t_msg)] if t >= now - 2.0]
        assert clocks.offset("F1") == float(np.quantile([d for _, d in window], 0.1))


def test_receipts_count_even_before_offsets_can_be_measured() -> None:
    clocks = ClockOffsets()
    clocks.observe("F1", 1, 5.0, 7.0, offset=False)  # our clock not on UNIX time yet
    assert clocks.receipt_age("F1", 7.5) == 0.5
    assert clocks.offset("F1") == 0.0
    assert clocks.offsets() == {}, "nothing measured: a status must not report 0 s"


def test_an_offset_below_the_resolution_is_taken_as_delay() -> None:
    clocks = ClockOffsets()
    for k in range(20):
        now = 50.0 + 0.1 * k
        clocks.observe("F2", k, now - 0.05, now)
    assert clocks.offset("F2") > 0.0
    assert clocks.correction("F2") == 0.0


def test_one_late_moment_of_our_own_does_not_become_an_offset() -> None:
    clocks = ClockOffsets()
    for k in range(30):
        now = 10.0 + 0.1 * k
        late = -0.8 if k == 3 else 0.03  # our telemetry was late once: a message "from the future"
        clocks.observe("L", k, now - late, now)
    assert clocks.correction("L") == 0.0


def test_a_bus_late_for_part_of_the_window_is_delay_not_an_offset() -> None:
    # half the window 2 s late (a busy broker), half on time: the states are extrapolated over
    # their real age, not moved onto our clock as if they were fresh
    clocks = ClockOffsets()
    for k in range(100):
        now = 100.0 + 0.1 * k
        clocks.observe("L", k, now - (2.0 if k % 20 < 10 else 0.03), now)
    assert clocks.correction("L") == 0.0
    assert abs(clocks.offset("L") - 0.03) < 1e-9


def test_states_late_for_a_while_do_not_push_the_fresh_ones_into_the_future() -> None:
    # the bus delivered 2.1 s late for 10 s (a busy broker), then caught up: the first fresh
    # states are no later than our clock, and must be taken
    clocks = ClockOffsets()
    for k in range(100):
        now = 100.0 + 0.1 * k
        clocks.observe("L", k, now - 2.1, now)
    now = 110.0
    assert clocks.offset("L") > 2.0
    assert now - 0.05 <= clocks.future_limit("L", now, slack_s=2.0) == now + 2.0
    # a neighbour whose clock runs 3 s ahead is learnt: its stamps are allowed its lead
    for k in range(100):
        t = 200.0 + 0.1 * k
        clocks.observe("F1", k, t + 3.0, t)
    assert abs(clocks.future_limit("F1", 210.0, slack_s=2.0) - 215.0) < 1e-9


def exchange(
    clock_j_s: float,
    *,
    link_i_s: float = 0.0,
    link_j_s: float = 0.0,
    bus_s: tuple[float, float] = (0.02, 0.06),
    seconds: float = 10.0,
) -> tuple[ClockOffsets, ClockOffsets]:
    """Vehicles i and j stamping states at 10 Hz for ``seconds`` (j's clock ``clock_j_s``
    ahead of i's; each one's "now" its own telemetry, ``link_*_s`` old; the bus taking
    ``bus_s`` (alternately)), then each one's status to the other: (i's clocks, j's)."""
    ci, cj = ClockOffsets(own_delay_s=link_i_s), ClockOffsets(own_delay_s=link_j_s)
    for k in range(int(seconds * 10)):
        true = 1000.0 + 0.1 * k
        bus = bus_s[k % 2]
        # j's sample at true time `true`, seen by i (i's now: its telemetry of the moment)
        ci.observe("j", k, true + clock_j_s, true + link_j_s + bus - link_i_s)
        cj.observe("i", k, true, true + link_i_s + bus - link_j_s + clock_j_s)
    ci.observe_reverse("j", cj.offset("i"), link_j_s)
    cj.observe_reverse("i", ci.offset("j"), link_i_s)
    return ci, cj


def test_both_directions_tell_a_clock_offset_from_a_delay_of_any_size() -> None:
    # 0.4 s apart (ArduCopter SITL instances launched 0.4 s apart in one second): one
    # direction cannot tell it from delay; with the other vehicle's measurement of us, it can
    one_way, _ = exchange(-0.4)
    one_way._tracks["j"].reverse_s = None
    assert one_way.correction("j") == 0.0, "one way: taken as delay"
    ci, cj = exchange(-0.4)
    assert abs(ci.correction("j") - 0.4) < 0.01 and abs(cj.correction("i") + 0.4) < 0.01
    # a broker 0.4 s late both ways is delay: the raw age stays, the states are extrapolated
    ci, _ = exchange(0.0, bus_s=(0.4, 0.45))
    assert abs(ci.correction("j")) < 0.03 and ci.offset("j") > 0.39
    # j on a 250 ms link: its states are older by that, which is no clock offset
    ci, cj = exchange(0.0, link_j_s=0.25)
    assert abs(ci.correction("j")) < 0.01 and abs(cj.correction("i")) < 0.01
    ci, _ = exchange(1.3, link_j_s=0.25, link_i_s=0.1)
    assert abs(ci.correction("j") + 1.3) < 0.01


def test_a_one_way_offset_near_the_threshold_is_taken_out_with_hysteresis() -> None:
    # three emulators on a loaded machine drifted 0.43-0.55 s apart: an offset that crosses
    # 0.5 s back and forth must not move the neighbour's extrapolation by 0.5 s each time
    clocks = ClockOffsets(window_s=1.0)
    said = []
    now = 0.0
    # (the offset for 2 s, whether it is taken out after): out beyond 0.5 s, in below 0.25 s
    for offset, out in ((0.3, False), (0.55, True), (0.43, True), (0.3, True), (0.2, False)):
        for _ in range(20):
            now += 0.1
            said.append(clocks.observe_offset("F2", now - offset, now))
        assert clocks.correction("F2") == pytest.approx(offset if out else 0.0), offset
    assert said.count(True) == 2, "taken out once (0.55 s), back once (0.2 s)"


def test_the_reference_keeps_within_the_autopilot_accelerations() -> None:
    m = parse_mission(_mission(), source="unit")
    p = control_params(m)
    c = Controller(
        p, 0, start_m=np.zeros(3), geofence=None, shaping=Shaping(a_xy_m_s2=2.5, a_z_m_s2=1.0)
    )
    q = np.array([[0.0, 0.0, 10.0], [-10.0, 0.0, 10.0]])
    v = np.zeros((2, 3))
    present = np.array([True, False])
    accs = []
    for k in range(40):
        sp = c.step(World(0.04 * k, q, v, present), "go")
        accs.append(sp.acc_m_s2)
        q[0] = sp.q_ref_m
        v[0] = sp.v_ref_m_s
    a = np.asarray(accs)
    assert np.hypot(a[1:, 0], a[1:, 1]).max() <= 2.5 + 1e-9
    assert np.abs(a[1:, 2]).max() <= 1.0 + 1e-9
    assert np.hypot(a[1:, 0], a[1:, 1]).max() > 2.4, "the leader does accelerate at the limit"


def test_neighbours_are_extrapolated_from_their_reference_when_they_send_one() -> None:
    st = StateMsg("L", 3, 10.0, (1.0, 0.0, 0.0), (0.0, 0.0, 0.0), "go", True, False, None,
                  (0.0, 0.0, 0.0), (2.0, 0.0, 0.0), (1.0, 0.0, 0.0))  # fmt: skip
    back = decode_state(encode_state(st))
    assert back.q_ref_m == (2.0, 0.0, 0.0) and back.v_ref_m_s == (1.0, 0.0, 0.0)
    q, v = extrapolate(back, 10.5, reference=True)
    assert np.allclose(q, [2.5, 0.0, 0.0]) and np.allclose(v, [1.0, 0.0, 0.0])
    q, _ = extrapolate(back, 10.5)
    assert np.allclose(q, [1.0, 0.0, 0.0]), "measured by default"


def test_extra_balls_repel_like_mission_balls() -> None:
    m = parse_mission(_mission(), source="unit")
    p = control_params(m)
    p2 = with_extra_balls(p, np.array([[20.0, 0.0, 10.0]]), np.array([2.0]))
    assert p2.m == p.m + 1
    c = Controller(p2, 0, start_m=np.zeros(3), geofence=None)
    q = np.array([[15.0, 0.0, 10.0], [5.0, 0.0, 10.0]])
    sp = c.step(World(0.0, q, np.zeros((2, 3)), np.array([True, False])), "go")
    assert sp.f_repulse[0] < -1.0, "pushed back from the silent vehicle ahead"


def test_arrival_is_declared_by_the_runtime_only_after_settle_time() -> None:
    """The phase machine moves to ARRIVED on obs.arrived; the runtime sets it only once the
    test held for tolerances.settle_s (checked end to end in test_flight); here: the machine
    does not arrive on in_slot alone."""
    m = PhaseMachine(is_leader=True, on_arrival="hold")
    m.phase = Phase.GO
    m.since_s = 0.0
    m.update(Observation(t_s=1.0, connected=True, armed=True, offboard_mode=True, in_slot=True))
    assert m.phase is Phase.GO
    m.update(Observation(t_s=2.0, connected=True, armed=True, offboard_mode=True, arrived=True))
    assert m.phase is Phase.ARRIVED


def test_a_preflight_refusal_fails_on_the_ground_without_arming() -> None:
    m = PhaseMachine(is_leader=False, on_arrival="hold")
    m.update(Observation(t_s=0.0, connected=True))
    assert m.phase is Phase.HEALTHY
    action = m.update(
        Observation(t_s=1.0, connected=True, healthy=True, preflight_error="1000.0 m from start")
    )
    assert action is None
    assert m.phase is Phase.FAILED
    assert m.outcome is not None and m.outcome.startswith("refused to start: 1000.0 m")


def test_flight_stats_see_every_phase_and_the_overshoot(tmp_path: Path) -> None:
    m = parse_mission(_mission(), source="unit")
    t = np.arange(0.0, 20.0, 0.04)
    names = np.asarray(["assemble", "go"])
    phase = np.where(t < 5.0, 0, 1).astype(np.int16)
    lead_x = np.clip((t - 5.0) * 8.0, 0.0, 103.0)  # 3 m past the target at x = 100
    lead = np.stack([lead_x, np.zeros_like(t), np.full_like(t, 10.0)], axis=1)
    # the follower comes within 1.5 m of the leader during assembly, then keeps 10 m
    fol = lead - np.array([10.0, 0.0, 0.0])
    fol[(t > 1.0) & (t < 2.0)] = lead[(t > 1.0) & (t < 2.0)] - np.array([1.5, 0.0, 0.0])
    for vid, q in (("L", lead), ("F1", fol)):
        d = tmp_path / vid
        d.mkdir()
        v = np.gradient(q, t, axis=0)
        np.savez(d / "samples.npz", t_s=t + 1e9, q_m=q, v_m_s=v, vel_sp_m_s=v + 0.2,
                 phase=phase, phase_names=names)  # fmt: skip
    st = flight_stats(m, {vid: tmp_path / vid for vid in ("L", "F1")})
    assert abs(st["min_separation_all_phases_m"] - 1.5) < 1e-6
    assert st["collisions_all_phases"] == 1
    assert abs(st["leader_overshoot_m"] - 3.0) < 1e-6
    assert abs(st["velocity_error_m_s"]["L"]["median"] - 0.2 * np.sqrt(3)) < 1e-6


def test_the_setpoint_leads_the_reference_by_the_lead_time_horizontally() -> None:
    m = parse_mission(_mission(), source="unit")
    p = control_params(m)
    q = np.array([[0.0, 0.0, 10.0], [-10.0, 0.0, 10.0]])
    present = np.array([True, False])
    sps = []
    for lead in (0.0, 0.5):
        c = Controller(p, 0, start_m=np.zeros(3), geofence=None,
                       shaping=Shaping(a_xy_m_s2=2.0, a_z_m_s2=1.0, lead_s=lead))  # fmt: skip
        c.step(World(0.0, q, np.zeros((2, 3)), present), "go")
        sps.append(c.step(World(0.04, q, np.zeros((2, 3)), present), "go"))
    a = sps[0].acc_m_s2
    assert np.allclose(sps[1].vel_m_s[:2] - sps[0].vel_m_s[:2], 0.5 * a[:2], atol=1e-9)
    assert sps[1].vel_m_s[2] == sps[0].vel_m_s[2]
