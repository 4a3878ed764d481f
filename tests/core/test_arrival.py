"""Arrival at obstructed slots (a follower settles where the obstacle lets it) and no follower
escape once the leader has arrived."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from companion.core import (
    EscapeState,
    SettleWindow,
    arrival,
    control_params,
    control_step,
    slot_status,
)
from companion.core.arrival import goal_blocked
from companion.core.simulator import SimResult, simulate
from companion.core.types import ControlParams
from companion.report.writer import build_summary
from tests.core.helpers import make_mission

# F1's final slot is (91.34, -5, 30); this ball's surface is 2 m from it (P_o = 15 m; a
# clearance of 1.5 m after the vehicle's radius): the repulsion, 133 m/s^2 at the slot, holds
# F1 off it even with the GNRON factor
NEAR_SLOT = {"balls": [{"center_m": [91.34, -11.0, 30.0], "radius_m": 4.0}]}


@pytest.fixture(scope="module")
def obstructed_run() -> tuple[Any, SimResult]:
    m = make_mission(obstacles=NEAR_SLOT).with_escape("rotating")
    return m, simulate(m)


def test_a_follower_at_an_obstructed_slot_arrives_and_its_error_is_reported(
    obstructed_run: tuple[Any, SimResult],
) -> None:
    m, r = obstructed_run
    assert r.reached and r.stop_reason == "arrived"
    summary = build_summary(m, r.trajectory, wall_time_s=1.0, reached=r.reached)
    # the true error is reported, not hidden: the repulsion holds F1 off its slot
    assert summary["final_tracking_error_m"] > m.tolerances.slot_tolerance_m
    assert "F1" in summary["obstructed_slots"]
    assert summary["collisions"] == 0
    err = r.trajectory.tracking_error_m[-1]
    assert err[1] == pytest.approx(summary["final_tracking_error_m"], rel=1e-5)  # 6 digits kept


def _settled_state(p: ControlParams, r: SimResult) -> tuple[np.ndarray, np.ndarray]:
    return r.trajectory.q_m[-1].copy(), r.trajectory.v_m_s[-1].copy()


def test_obstructed_slot_needs_a_slow_settled_follower(
    obstructed_run: tuple[Any, SimResult],
) -> None:
    m, r = obstructed_run
    p = control_params(m)
    q, v = _settled_state(p, r)
    in_slot, obstructed = slot_status(p, q, v)
    assert in_slot[1] and obstructed[1]
    moving = v.copy()
    moving[1] = [1.0, 0.0, 0.0]  # faster than goal speed
    in_slot, obstructed = slot_status(p, q, moving)
    assert not in_slot[1] and not obstructed[1]
    pushed = q.copy()
    pushed[1] += [0.0, 3.0, 0.0]  # off the equilibrium: the net force is large
    in_slot, obstructed = slot_status(p, pushed, v)
    assert not in_slot[1] and not obstructed[1]


def test_a_companion_judging_only_itself_gets_the_swarm_verdict_for_its_row(
    obstructed_run: tuple[Any, SimResult],
) -> None:
    m, r = obstructed_run
    p = control_params(m)
    q, v = _settled_state(p, r)
    full = arrival(p, q, v)
    assert full.obstructed[1]
    for i in range(p.n):
        mine = arrival(p, q, v, rows=np.array([i]))
        for field in ("in_place", "obstructed", "blocked", "residual_m", "allowed_m",
                      "excess_m", "goal_clearance_m"):  # fmt: skip
            assert np.array_equal(
                getattr(mine, field)[i], getattr(full, field)[i], equal_nan=field[-2:] == "_m"
            ), (i, field)
        others = np.arange(p.n) != i
        assert not mine.obstructed[others].any()  # no geometry for the rest


def test_a_follower_off_a_free_slot_is_not_in_it() -> None:
    # no ball anywhere near the final slots: only the slot tolerance counts
    m = make_mission(obstacles={"balls": [{"center_m": [50.0, 40.0, 30.0], "radius_m": 4.0}]})
    p = control_params(m)
    q = np.array([p.target_m, p.target_m + p.offsets_m[1], p.target_m + p.offsets_m[2]])
    q[1] += [0.0, 0.8, 0.0]
    in_slot, obstructed = slot_status(p, q, np.zeros_like(q))
    assert not in_slot[1] and not obstructed.any()
    assert in_slot[2] and not in_slot[0]


def test_arrival_is_judged_on_the_mean_over_the_settle_window() -> None:
    m = make_mission(obstacles={"balls": [{"center_m": [50.0, 40.0, 30.0], "radius_m": 4.0}]})
    p = control_params(m)
    settle = m.tolerances.settle_s
    window = SettleWindow(p, settle)
    slots = np.array([p.target_m, p.target_m + p.offsets_m[1], p.target_m + p.offsets_m[2]])
    v = np.zeros_like(slots)
    seen, instant = [], []
    for k in range(int(4 * settle / 0.05)):
        t = 0.05 * k
        q = slots.copy()
        # F1 wanders 0.3 / 0.6 m off its slot (as a drifting estimate does): in and out of
        # the 0.5 m tolerance at every other sample, 0.45 m on average
        q[1] += [0.0, 0.3 if k % 2 else 0.6, 0.0]
        a = arrival(p, q, v)
        instant.append(bool(a.arrived))
        seen.append(window.add(t, a, v).all())
    assert instant.count(True) == len(instant) // 2, "the instant test flaps"
    first = seen.index(True)
    assert 0.05 * first == pytest.approx(settle), "in once the window spans settle_s"
    assert all(seen[first:])
    # 0.55 m on average is not in place; nor is one missing sample, nor a mean speed too high
    for k in range(int(2 * settle / 0.05)):
        q = slots.copy()
        q[1] += [0.0, 0.5 if k % 2 else 0.6, 0.0]
        last = window.add(10.0 + 0.05 * k, arrival(p, q, v), v)
    assert not last[1] and last[0] and last[2]
    window.reset()
    gone = np.array([True, True, False])
    n = int(2 * settle / 0.05)
    for k in range(n):
        present = gone if k == n - 5 else np.ones(3, dtype=bool)  # within the last settle_s
        moving = v.copy()
        moving[0] = [0.6, 0.0, 0.0]  # faster than goal_speed_m_s throughout
        last = window.add(20.0 + 0.05 * k, arrival(p, slots, moving, present), moving)
    assert not last[2] and not last[0] and last[1]


# F1 stuck behind a ball between it and its slot: the follower detector fires unless the
# leader has arrived.
BEHIND = {"balls": [{"center_m": [85.0, -5.0, 30.0], "radius_m": 3.0}]}


def _hold_follower(leader_at_m: list[float], seconds: float) -> list[bool]:
    m = make_mission(obstacles=BEHIND).with_escape("rotating")
    p = control_params(m)
    q = np.array(
        [
            leader_at_m,
            [75.0, -5.0, 30.0],  # F1, 16 m behind its slot, the ball in between
            np.asarray(leader_at_m) + p.offsets_m[2],
        ]
    )
    esc = EscapeState.initial(p.n)
    active = []
    for k in range(int(seconds * 100) + 1):
        out = control_step(p, q, np.zeros_like(q), k * 0.01, esc)
        esc = out.escape
        active.append(bool(esc.active[1]))
    return active


def test_a_follower_escapes_while_the_leader_has_not_arrived() -> None:
    # the leader 3 m short of the target (outside the goal radius): F1 is trapped, it escapes
    active = _hold_follower([97.0, 0.0, 30.0], 6.0)
    assert any(active)


def test_no_follower_escape_once_the_leader_has_arrived() -> None:
    active = _hold_follower([100.0, 0.0, 30.0], 6.0)
    assert not any(active)


def test_an_active_follower_field_is_released_when_the_leader_arrives() -> None:
    m = make_mission(obstacles=BEHIND).with_escape("rotating")
    p = control_params(m)
    away = np.array([97.0, 0.0, 30.0])
    q = np.array([away, [75.0, -5.0, 30.0], away + p.offsets_m[2]])
    esc = EscapeState.initial(p.n)
    k = 0
    while not esc.active[1]:
        esc = control_step(p, q, np.zeros_like(q), k * 0.01, esc).escape
        k += 1
        assert k < 1000, "the follower never escaped"
    q[0] = p.target_m
    q[2] = p.target_m + p.offsets_m[2]
    out = control_step(p, q, np.zeros_like(q), k * 0.01, esc)
    assert not out.escape.active[1]
    assert np.all(out.f_escape[1] == 0.0)


def _follower_escapes_behind_a_ball(
    ball_near_leader: bool, ball_m: tuple[float, float, float] = (22.02, -15.0, 30.0)
) -> bool:
    """Leader held still 50 m from the target (no progress), F1 5 m behind its slot with a
    small ball in between (or at ``ball_m``): does F1's field trigger within 10 s?"""
    balls = [{"center_m": list(ball_m), "radius_m": 1.0}]  # 30 m from the leader
    if ball_near_leader:
        balls.append({"center_m": [50.0, 12.0, 30.0], "radius_m": 5.0})
    slots = [
        {"vehicle": "F1", "distance_m": 30.0, "bearing_deg": 30.0},  # slot (24.02, -15, 30)
        {"vehicle": "F2", "distance_m": 10.0, "bearing_deg": -30.0},
    ]
    m = make_mission(obstacles={"balls": balls}, formation={"slots": slots})
    p = control_params(m.with_escape("rotating"))
    lead = np.array([50.0, 0.0, 30.0])
    q = np.array([lead, [19.02, -15.0, 30.0], lead + p.offsets_m[2]])
    esc = EscapeState.initial(p.n)
    for k in range(1001):
        out = control_step(p, q, np.zeros_like(q), k * 0.01, esc)
        esc = out.escape  # (the leader held by F1's pull may escape too: not asked here)
        if esc.active[1]:
            return True
    return False


def test_a_leader_stuck_at_an_obstacle_lets_followers_escape_off_their_slots() -> None:
    # narrow-gap rule: the formation may be held by one blocked follower near its slot
    assert _follower_escapes_behind_a_ball(ball_near_leader=True)


def test_a_leader_held_only_by_its_followers_lets_the_pinned_one_escape() -> None:
    # no obstacle near the leader: F1 (5 m off, under follower_min_error_m) is pinned against a
    # ball AHEAD of it on the formation's way; it holds the formation back, so it escapes
    # (issue 11: before, no field fired and the 20-vehicle formation stopped for good)
    assert _follower_escapes_behind_a_ball(ball_near_leader=False)


def test_a_follower_with_a_ball_beside_it_is_not_let_off_its_slot() -> None:
    # the ball 4 m to F1's side does not hold the formation back: no escape (letting every
    # follower near a ball escape tangles them among the balls)
    assert not _follower_escapes_behind_a_ball(ball_near_leader=False, ball_m=(19.02, -19.0, 30.0))


# ---------------------------------------------------------------- the honest rule (issue 11)


def test_obstructed_slot_summary_gives_strict_result_residual_and_why(
    obstructed_run: tuple[Any, SimResult],
) -> None:
    m, r = obstructed_run
    summary = build_summary(m, r.trajectory, wall_time_s=1.0, reached=r.reached)
    assert summary["reached"] and not summary["strict_reached"]
    (entry,) = summary["obstructed"]
    assert entry["vehicle"] == "F1" and entry["goal"] == "slot"
    assert entry["residual_m"] <= entry["allowed_m"] + m.tolerances.slot_tolerance_m
    assert entry["residual_m"] > m.tolerances.slot_tolerance_m
    assert entry["goal_clearance_m"] < m.gains.p_o_m and "obstacle" in entry["why"]
    # the leader is AT the target: a follower held off its slot no longer drags it away
    assert summary["final_distance_to_target_m"] <= m.tolerances.goal_radius_m


def test_a_follower_held_beside_the_target_does_not_hold_the_leader_off_it() -> None:
    """Issue 11 (sweep, 8 % and 12 % density, seed 1: t_max with the leader static 3.3 m
    past the target): the ball over F1's slot holds F1 4-5 m from the target, within the
    leader's formation push and avoidance. Within d* the leader has the right of way over a
    follower whose slot is obstructed, and that follower's formation force is gone: the
    leader stands at the target, F1 at the nearest point the ball lets it reach, and no
    vehicle comes within the minimum separation of another."""
    ball = {"center_m": [89.0, -6.0, 30.0], "radius_m": 6.0}  # F1's slot is inside it
    m = make_mission(obstacles={"balls": [ball]}, sim={"t_max_s": 120.0}).with_escape("rotating")
    r = simulate(m)
    s = build_summary(m, r.trajectory, wall_time_s=1.0, reached=r.reached)
    assert r.stop_reason == "arrived" and s["collisions"] == 0
    assert s["final_distance_to_target_m"] <= m.tolerances.goal_radius_m
    assert "F1" in s["obstructed_slots"]
    assert s["min_separation_m"] > m.limits.min_separation_m
    q = r.trajectory.q_m[-1]
    assert float(np.linalg.norm(q[1] - q[0])) < 5.0  # within the push it no longer feels


def test_a_slot_a_few_metres_from_a_ball_is_reached_strictly() -> None:
    """Issue 11 (strict = reported): F1's slot 5 m clear of a ball's surface, inside its reach
    (P_o = 15 m), where the full repulsion (2.7 m/s^2) would hold F1 2.7 m off. Near the
    target the slot carries the GNRON factor (``goal_factor``: along the ray the slot is
    pushed along the attraction beats the weakened push, and the surface is farther than
    s0 / 2), so it is an equilibrium: F1 stands on it, the run is strictly in place, nothing
    is listed as obstructed."""
    ball = {"center_m": [91.34, -14.5, 30.0], "radius_m": 4.0}
    m = make_mission(obstacles={"balls": [ball]}).with_escape("rotating")
    p = control_params(m)
    goal = p.target_m + p.offsets_m
    blocked, may = goal_blocked(p, goal, np.arange(p.n))
    assert may[1] and not blocked[1]
    r = simulate(m)
    s = build_summary(m, r.trajectory, wall_time_s=1.0, reached=r.reached)
    assert s["reached"] and s["strict_reached"] and s["obstructed_slots"] == []
    assert s["collisions"] == 0
    assert r.trajectory.tracking_error_m[-1][1] <= m.tolerances.slot_tolerance_m
    # 3 m nearer (NEAR_SLOT), the weakened push still beats the attraction just off the slot:
    # it stays obstructed, the honest rule
    p2 = control_params(make_mission(obstacles=NEAR_SLOT))
    assert goal_blocked(p2, p2.target_m + p2.offsets_m, np.arange(p2.n))[0][1]


def test_a_far_ball_on_the_push_ray_does_not_obstruct_a_slot() -> None:
    """The GNRON ray test looks only where the factor matters (sigma <= 0.8, out to s0 4^(1/n))
    and up to where the ray meets a ball: a second ball 20 m out along the ray F1's slot is
    pushed along (as seen in 12 % random fields) left that slot obstructed when the ray ran
    to 2 P_o. With it the slot of the test above still carries the factor and is reached."""
    ball = {"center_m": [91.34, -14.5, 30.0], "radius_m": 4.0}
    p = control_params(make_mission(obstacles={"balls": [ball]}))
    goal = p.target_m + p.offsets_m
    away = goal[1] - np.asarray(ball["center_m"])
    far = goal[1] + 20.0 * away / np.linalg.norm(away)
    second = {"center_m": [float(x) for x in far], "radius_m": 3.0}
    m = make_mission(obstacles={"balls": [ball, second]}).with_escape("rotating")
    p2 = control_params(m)
    blocked, may = goal_blocked(p2, p2.target_m + p2.offsets_m, np.arange(p2.n))
    assert may[1] and not blocked[1]
    r = simulate(m)
    s = build_summary(m, r.trajectory, wall_time_s=1.0, reached=r.reached)
    assert s["reached"] and s["strict_reached"] and s["obstructed_slots"] == []
    assert s["collisions"] == 0


def test_verdict_does_not_depend_on_how_long_it_waits() -> None:
    verdicts = []
    for settle_s in (2.0, 12.0):
        m = make_mission(obstacles=NEAR_SLOT, tolerances={"settle_s": settle_s})
        r = simulate(m.with_escape("rotating"))
        s = build_summary(m, r.trajectory, wall_time_s=1.0, reached=r.reached)
        verdicts.append((r.reached, r.stop_reason, s["obstructed_slots"], s["strict_reached"]))
    assert verdicts[0] == verdicts[1] == (True, "arrived", ["F1"], False)


def test_a_follower_stuck_behind_a_ball_far_from_its_slot_has_not_arrived() -> None:
    """Issue 11: plain APF exited 0 with a follower 12.8 m behind a ball from its slot. The
    ball may even reach the slot: the allowance is the segment slot -> nearest reachable point,
    not 'wherever the follower stopped'."""
    ball = {"center_m": [91.34, -9.0, 30.0], "radius_m": 3.0}  # surface 1 m from F1's slot
    p = control_params(make_mission(obstacles={"balls": [ball]}))
    goal = p.target_m + p.offsets_m
    q = goal.copy()
    q[1] = [91.34, -16.0, 30.0]  # behind the ball, 11 m from its slot
    a = arrival(p, q, np.zeros_like(q))
    assert a.blocked[1] and not a.in_place[1] and not a.arrived
    assert a.allowed_m[1] < 6.0  # about 4 m: far short of the 11 m it is off
    # at its nearest reachable point it counts, and says so
    q[1] = a.reachable_m[1]
    a2 = arrival(p, q, np.zeros_like(q))
    assert a2.arrived and a2.obstructed[1] and not a2.strict


def test_leader_must_be_at_the_target() -> None:
    """Followers in place, leader 1.39 m past the target: not arrived (it is not obstructed:
    with GNRON the target stays an equilibrium even next to a ball)."""
    p = control_params(make_mission(obstacles=NEAR_SLOT))
    q = p.target_m + p.offsets_m
    q[0] = p.target_m + [1.39, 0.0, 0.0]
    q[1:] = q[0] + p.offsets_m[1:]
    a = arrival(p, q, np.zeros_like(q))
    assert not a.in_place[0] and not a.blocked[0] and not a.arrived
    q[0] = p.target_m + [0.6, 0.0, 0.0]
    q[1:] = q[0] + p.offsets_m[1:]
    q[1] += [0.0, 1.0, 0.0]  # pushed 1 m off its slot by the ball: between slot and p*
    a = arrival(p, q, np.zeros_like(q))
    assert a.arrived and a.obstructed[1] and not a.strict
    q[1] = a.reachable_m[1] + [0.0, 1.0, 0.0]  # 1 m beyond its nearest reachable point
    assert not arrival(p, q, np.zeros_like(q)).arrived


def test_a_static_formation_within_the_tolerances_has_arrived_strictly() -> None:
    """Issue 11: every follower within 0.5 m of its slot and the leader past the target ran to
    t_max. Within the tolerances (leader 0.95 m off, followers 0.45 m) it is a strict success,
    whatever obstacle is near; 1.05 m off it is not."""
    p = control_params(make_mission(obstacles=NEAR_SLOT))
    for lead_off, ok in ((0.95, True), (1.05, False)):
        q = p.target_m + p.offsets_m
        q[0] = p.target_m + [lead_off, 0.0, 0.0]
        q[1:] = q[0] + p.offsets_m[1:] + [[0.0, 0.45, 0.0], [-0.45, 0.0, 0.0]]
        a = arrival(p, q, np.zeros_like(q))
        assert a.arrived is ok and a.strict is ok
        assert not a.obstructed.any()


def test_a_run_that_never_arrived_is_no_strict_success() -> None:
    """strict_reached is the strict part of a success: a run that did not arrive (here cut
    short by its producer) is not strict because its last sample happens to be in place (the
    stack's 2 m drift run reported strict_reached true beside reached false)."""
    m = make_mission()
    r = simulate(m.with_escape("rotating"))
    assert r.reached
    done = build_summary(m, r.trajectory, wall_time_s=1.0, reached=True)
    assert done["strict_reached"]
    cut = build_summary(m, r.trajectory, wall_time_s=1.0, reached=False)
    assert not cut["strict_reached"] and not cut["reached"]


def test_a_swarm_that_arrived_strictly_stays_a_strict_success_after_a_gust() -> None:
    """Issue 11 (strict = reported): strict_reached is also judged over the settle window as
    the arrival is, not only on the last sample: on the stack the logs go on after it, and
    wind 10 m/s with 4 m/s gusts reported reached beside strict_reached false because a gust
    had pushed two followers 0.9 m off their slots at the last sample."""
    m = make_mission()
    r = simulate(m.with_escape("rotating"))
    assert r.reached
    t = r.trajectory
    # the logs go on for 2 s after the arrival (the simulator stops at it), then a gust blows
    # F1 1.5 m off its slot (tolerance 0.5 m) at the last sample
    k, dt = 20, float(t.t_s[-1] - t.t_s[-2])
    more: dict[str, Any] = {}
    for fld in dataclasses.fields(t):
        x = getattr(t, fld.name)
        if isinstance(x, np.ndarray) and x.ndim and x.shape[0] == t.n_samples:
            more[fld.name] = np.concatenate([x, np.repeat(x[-1:], k, axis=0)])
    more["t_s"] = np.concatenate([t.t_s, t.t_s[-1] + dt * np.arange(1, k + 1)])
    more["q_m"][-1, 1] += (0.0, 1.5, 0.0)
    gust = dataclasses.replace(t, **more)
    s = build_summary(m, gust, wall_time_s=1.0, reached=True)
    assert s["reached"] and s["strict_reached"]
    # a swarm that was only ever in place thanks to an allowance is no strict success
    q = t.q_m.copy()
    q[:, 1] += (0.0, 1.5, 0.0)
    off = dataclasses.replace(t, q_m=q)
    assert not build_summary(m, off, wall_time_s=1.0, reached=True)["strict_reached"]
