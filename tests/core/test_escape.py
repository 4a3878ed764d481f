"""The rotating field: fires when truly stuck (not at the goal), is perpendicular to the
repulsion, follows the leader's axis, and stays off with the traditional APF."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from companion.core import EscapeState, control_params, control_step
from companion.core.types import ControlOutput, ControlParams
from tests.core.helpers import make_mission

LEADER_ONLY = {
    "vehicles": [{"id": "L", "start_m": [0.0, 0.0, 30.0]}],
    "formation": {"slots": []},
}


def _stall_point(p: ControlParams) -> np.ndarray:
    """Where attraction and repulsion balance on the start-obstacle-target line."""
    best_x, best = 0.0, np.inf
    for x in np.linspace(30.0, 41.4, 2000):
        q = np.array([[x, 0.0, 30.0]])
        out = control_step(p, q, np.zeros((1, 3)), 0.0, EscapeState.initial(1))
        f = abs(out.f_attract[0, 0] + out.f_repulse[0, 0])
        if f < best:
            best_x, best = x, f
    return np.array([[best_x, 0.0, 30.0]])


def _hold(
    p: ControlParams, q: np.ndarray, seconds: float, esc: EscapeState | None = None
) -> list[ControlOutput]:
    """Evaluate the law at 100 Hz with the vehicles held still (a perfect trap)."""
    esc = esc or EscapeState.initial(p.n)
    outs = []
    for k in range(int(seconds * 100) + 1):
        out = control_step(p, q, np.zeros_like(q), k * 0.01, esc)
        esc = out.escape
        outs.append(out)
    return outs


def test_detector_fires_in_the_collinear_trap_and_field_is_perpendicular() -> None:
    p = control_params(make_mission(**LEADER_ONLY))
    q = _stall_point(p)
    outs = _hold(p, q, 2.0)
    first = next(k for k, o in enumerate(outs) if o.escape.active[0])
    # stalled from t = 0, confirmed after escape.confirm_s (0.5 s)
    assert 0.5 - 1e-9 <= first * 0.01 <= 0.52
    last = outs[-1]
    fe, fr = last.f_escape[0], last.f_repulse[0]
    assert np.linalg.norm(fe) > 0.4
    assert abs(fe @ fr) <= 1e-9 * np.linalg.norm(fe) * np.linalg.norm(fr)
    assert last.escape.activations[0] == 1  # latched, not re-triggered every step
    np.testing.assert_allclose(np.linalg.norm(last.escape.axis[0]), 1.0)


def test_detector_stays_off_with_traditional_apf() -> None:
    p = control_params(make_mission(**LEADER_ONLY), escape="none")
    outs = _hold(p, _stall_point(p), 2.0)
    assert not any(o.escape.active.any() for o in outs)
    assert all(np.all(o.f_escape == 0.0) for o in outs)


def test_detector_does_not_fire_at_the_goal_next_to_an_obstacle() -> None:
    # target 2 m in front of a ball surface, the obstacle opposing the approach direction
    m = make_mission(
        **LEADER_ONLY,
        target_m=[38.0, 0.0, 30.0],
        obstacles={"balls": [{"center_m": [45.0, 0.0, 30.0], "radius_m": 4.0}]},
    )
    p = control_params(m)
    q = np.array([[38.0, 0.0, 30.0]])
    outs = _hold(p, q, 10.0)
    assert outs[0].f_repulse[0, 0] < 0  # the obstacle does push (toward the start)
    assert not any(o.escape.active.any() for o in outs)


def test_follower_turns_about_the_leaders_axis() -> None:
    p = control_params(make_mission())
    # leader past the ball (centre [50, 0, 30], radius 8), F1 blocked by it on the way to its slot
    q = np.array([[75.0, 5.0, 30.0], [40.0, 1.0, 30.0], [66.3, 10.0, 30.0]])
    up = np.array([0.0, 0.0, 1.0])
    init = EscapeState.initial(p.n).with_leader_axis(p.leader, up, active=True)
    esc = replace(
        init,
        active=np.array([True, True, False]),
        axis=np.array([up, [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]),  # F1's own axis: along x
        since_s=np.zeros(p.n),
        activations=np.array([1, 1, 0]),
    )
    out = control_step(p, q, np.zeros_like(q), 0.1, esc)
    assert out.escape.active[1]
    fe, fr = out.f_escape[1], out.f_repulse[1]
    assert np.linalg.norm(fe) > 0.1
    assert abs(fe @ up) < 1e-9  # turns about the leader's vertical axis, not its own x axis
    assert abs(fe @ fr) < 1e-9 * np.linalg.norm(fe) * np.linalg.norm(fr)


def test_absent_vehicles_exert_nothing_and_keep_their_state() -> None:
    p = control_params(make_mission())
    q = np.array([[0.0, 0.0, 30.0], [-8.660254, -5.0, 30.0], [np.nan, np.nan, np.nan]])
    present = np.array([True, True, False])
    out = control_step(p, q, np.zeros_like(q), 0.0, EscapeState.initial(3), present)
    assert np.all(np.isfinite(out.u)) and np.all(out.u[2] == 0.0)
    far = np.vstack([q[:2], [[1e3, 1e3, 30.0]]])
    full = control_step(p, far, np.zeros_like(q), 0.0, EscapeState.initial(3))
    assert not np.allclose(full.f_formation[1], out.f_formation[1])  # F2 present: it pulls
    # with F2 masked the formation force on F1 is its pair force with the leader only
    d = q[1] - q[0]
    r = np.linalg.norm(d)
    expect = -p.k_a * (1 - p.d_des_m[1, 0] ** 2 / r**2) * d / r
    np.testing.assert_allclose(out.f_formation[1], expect, atol=1e-12)


def _trap_activations(memory_radius_m: float) -> int:
    """The leader held 20 s in the collinear trap, each activation timed out after 1 s."""
    esc = {"timeout_s": 1.0, "cooldown_s": 0.5, "memory_radius_m": memory_radius_m, "guide": False}
    p = control_params(make_mission(**LEADER_ONLY, escape=esc))
    return int(_hold(p, _stall_point(p), 20.0)[-1].escape.activations[0])


def test_escapes_around_one_place_are_remembered_and_capped() -> None:
    """Issue 11: the escape circled one cluster (67 activations). An activation is not started
    within memory_radius_m of max_repeats (3) earlier ones; forgetting (radius 0) re-fires."""
    assert _trap_activations(10.0) == 3
    assert _trap_activations(0.0) >= 8


def test_no_escape_for_a_vehicle_already_at_the_nearest_point_its_goal_allows() -> None:
    """A follower's slot inside a ball: the follower stalled at the nearest free point on its
    side (repulsion against its slot, far from it) has nowhere better to go: its field stays
    off (issue 11: the fields fired 58-68 times and the followers orbited for 200 s)."""
    from companion.core import arrival

    m = make_mission(
        vehicles=[
            {"id": "L", "start_m": [0.0, 0.0, 30.0]},
            {"id": "F1", "start_m": [-10.0, 0.0, 30.0]},
        ],
        formation={"slots": [{"vehicle": "F1", "offset_m": [-10.0, 0.0, 0.0]}]},
        obstacles={"balls": [{"center_m": [92.0, 0.0, 30.0], "radius_m": 6.0}]},
    )
    p = control_params(m)
    lead = p.target_m + [2.0, 0.0, 0.0]  # held 2 m past the target: not arrived yet
    q = np.array([lead, [80.0, 0.0, 30.0]])
    a = arrival(p, q, np.zeros((2, 3)))
    assert a.blocked[1] and not a.arrived
    q[1] = a.reachable_m[1]
    assert float(np.linalg.norm(q[1] - (lead + p.offsets_m[1]))) > p.trigger_min_m[1]
    outs = _hold(p, q, 10.0)
    assert float(np.linalg.norm(outs[0].f_repulse[1])) > 1.0
    assert not any(o.escape.active.any() for o in outs)
    # 3 m farther out on the same side it is not as near as the ball allows: it escapes
    q[1] = a.reachable_m[1] + [-3.0, 0.0, 0.0]
    assert any(o.escape.active[1] for o in _hold(p, q, 10.0))
