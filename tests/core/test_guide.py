"""The leader's guide: the pull point along the lone-vehicle shortest path, the path kept off
the balls by the formation's half width and above the floor, and what it buys in a cup."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core import control_params
from companion.core.guide import carrot, half_width_m, plan
from companion.core.shortest import shortest_path
from companion.core.simulator import simulate
from companion.report.metrics import path_length_m
from tests.core.helpers import make_mission


def test_the_pull_point_is_lookahead_along_the_path_beyond_the_nearest_point() -> None:
    path = np.array([[0.0, 0.0, 0.0], [50.0, 0.0, 0.0], [50.0, 50.0, 0.0]])
    point, corner, off = carrot(path, np.array([10.0, 3.0, 0.0]), 12.0)
    np.testing.assert_allclose(point, [22.0, 0.0, 0.0])
    np.testing.assert_allclose(corner, [50.0, 0.0, 0.0])
    assert off == pytest.approx(3.0)
    # round the bend: 45 m along the first leg + 7 m up the second
    point, corner, _ = carrot(path, np.array([45.0, -1.0, 0.0]), 12.0)
    np.testing.assert_allclose(point, [50.0, 7.0, 0.0])
    # near the end the pull point is the end itself
    point, _, _ = carrot(path, np.array([50.0, 45.0, 0.0]), 12.0)
    np.testing.assert_allclose(point, [50.0, 50.0, 0.0])


def test_the_guide_keeps_the_formation_half_width_off_the_balls() -> None:
    m = make_mission(escape={"method": "rotating", "guide": True})
    p = control_params(m)
    assert half_width_m(p) == pytest.approx(5.0)  # F1, F2 10 m behind at +-30 deg: +-5 m across
    path = plan(p, np.array(m.vehicles[0].start_m))
    c, r = p.centers_m[0], p.radii_m[0]
    grown = r + p.vehicle_radius_m + p.escape.guide_clearance_m + 5.0
    # the graph's path: on lattice points of the grown ball, its legs outside it
    s = np.linspace(0.0, 1.0, 200)[:, None]
    legs = np.concatenate([a + s * (b - a) for a, b in zip(path[:-1], path[1:], strict=True)])
    assert np.linalg.norm(legs - c, axis=1).min() >= grown * (1.0 - 1e-6)


def test_a_wide_formation_counts_at_most_guide_half_width_max_m() -> None:
    m = make_mission(
        vehicles=[{"id": "L", "start_m": [0.0, 0.0, 30.0]}],
        formation={"lattice": {"shape": "triangular", "count": 20, "side_m": 10.0}},
        escape={"method": "rotating", "guide": True},
    )
    p = control_params(m)
    assert half_width_m(p) == pytest.approx(25.0)  # the fifth row: 5 of 6, +-25 m
    assert p.escape.guide_half_width_max_m == 12.0
    path = plan(p, np.array([0.0, 0.0, 30.0]))
    s = np.linspace(0.0, 1.0, 400)[:, None]
    legs = np.concatenate([a + s * (b - a) for a, b in zip(path[:-1], path[1:], strict=True)])
    gap = np.linalg.norm(legs - p.centers_m[0], axis=1).min() - p.radii_m[0] - 0.5
    assert 12.0 * (1.0 - 1e-6) <= gap < 25.0 * 0.8  # grown by 12 m, not by 25


def test_without_a_geofence_the_guide_stays_above_the_floor() -> None:
    # a broad row of balls 5 m apart right above the line: under their seams would be
    # shortest, but below the 2 m floor
    balls = [{"center_m": [50.0, y, 10.0], "radius_m": 8.0} for y in range(-100, 101, 5)]
    m = make_mission(
        vehicles=[{"id": "L", "start_m": [0.0, 0.0, 4.0]}],
        formation={"slots": []},
        target_m=[100.0, 0.0, 4.0],
        obstacles={"balls": balls},
        escape={"method": "rotating", "guide": True},
    )
    p = control_params(m)
    path = plan(p, np.array([0.0, 0.0, 4.0]))
    assert path[:, 2].min() >= 2.0 - 1e-9
    assert path[:, 2].max() > 17.0  # over the row (its seams, grown by the vehicle radius)
    free = shortest_path(path[0], path[-1], p.centers_m, p.radii_m, inflate_m=0.5)
    assert free is not None and free.points_m[:, 2].min() < 2.0  # unconstrained: under the row


def _cup(x0: float, r_cup: float, r_ball: float) -> list[dict[str, object]]:
    """Balls on a half circle of radius r_cup round (x0, 0, 30), open toward the start."""
    n = math.ceil(math.pi / (1.6 * r_ball / r_cup))
    return [
        {
            "center_m": [
                x0 + r_cup * math.cos(a),
                r_cup * math.sin(a),
                30.0,
            ],
            "radius_m": r_ball,
        }
        for a in np.linspace(-math.pi / 2, math.pi / 2, n + 1)
    ]


def test_a_guided_leader_flies_round_a_cup_instead_of_into_it() -> None:
    length = {}
    for guide in (False, True):
        m = make_mission(
            target_m=[200.0, 0.0, 30.0],
            obstacles={"balls": _cup(100.0, 25.0, 6.0)},
            escape={"method": "rotating", "guide": guide},
            sim={"dt_s": 0.05, "t_max_s": 200.0},
        )
        r = simulate(m)
        assert r.reached and r.min_clearance_m > 0.0 and r.contacts == 0
        q = r.trajectory.q_m[:, r.trajectory.leader]
        length[guide] = path_length_m(q)
        if guide:
            assert int(r.escape_activations.sum()) == 0  # never stuck: no field needed
    p = control_params(m)
    sp = shortest_path(q[0], p.target_m, p.centers_m, p.radii_m, inflate_m=1.0)
    assert sp is not None
    assert length[True] / sp.length_m < 1.05
    assert length[False] / sp.length_m > 1.2  # into the cup and out again


def test_while_the_planner_is_busy_the_old_guide_or_the_target_pulls() -> None:
    from companion.core.guide import guide_step

    m = make_mission(escape={"method": "rotating", "guide": True})
    p = control_params(m)
    q = np.array(m.vehicles[0].start_m, dtype=float)
    busy = lambda params, at: None  # noqa: E731  (a planner that has no answer yet)
    point, path, planned = guide_step(p, q, 0.0, np.zeros((0, 3)), -np.inf, busy)
    np.testing.assert_allclose(point, p.target_m)  # no guide yet: the target's own pull
    assert path.shape[0] == 0 and planned == -np.inf
    old = plan(p, q)
    off = q + np.array([0.0, 0.0, 15.0])  # 15 m off the guide: it would be planned again
    point, path, planned = guide_step(p, off, 10.0, old, 0.0, busy)
    assert path is old and planned == 0.0  # kept, with its pull point, until the answer
    np.testing.assert_allclose(point, carrot(old, off, p.escape.guide_lookahead_m)[0])
    new = plan(p, off)
    point, path, planned = guide_step(p, off, 10.0, old, 0.0, lambda params, at: new)
    assert path is new and planned == 10.0
