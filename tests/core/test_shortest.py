"""The lone-vehicle shortest path among balls: known answers (straight line, the tangent-arc
length round one ball), feasibility and its speed on a cluttered field."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from companion.core.shortest import shortest_path


def _round_one_ball(start: np.ndarray, goal: np.ndarray, c: np.ndarray, a: float) -> float:
    """Closed form: two tangents and the arc between their tangent points in the plane of
    start, goal and centre (or the straight line when it clears the ball)."""
    d1, d2 = float(np.linalg.norm(start - c)), float(np.linalg.norm(goal - c))
    gamma = math.acos(float(np.dot(start - c, goal - c)) / (d1 * d2))
    arc = gamma - math.acos(a / d1) - math.acos(a / d2)
    if arc <= 0.0:
        return float(np.linalg.norm(goal - start))
    return math.sqrt(d1 * d1 - a * a) + math.sqrt(d2 * d2 - a * a) + a * arc


def test_no_obstacle_is_the_straight_line() -> None:
    s, g = np.array([0.0, 0.0, 20.0]), np.array([200.0, 30.0, 50.0])
    sp = shortest_path(s, g, np.zeros((0, 3)), np.zeros(0), inflate_m=1.0)
    assert sp is not None
    assert sp.length_m == pytest.approx(float(np.linalg.norm(g - s)), rel=1e-12)
    # a ball beside the line (clear even when grown) changes nothing
    sp = shortest_path(s, g, np.array([[100.0, 40.0, 0.0]]), np.array([5.0]), inflate_m=1.0)
    assert sp is not None and sp.points_m.shape[0] == 2


@pytest.mark.parametrize(
    ("radius", "x", "y_off"),
    [(5.0, 60.0, 0.0), (10.0, 100.0, 0.0), (30.0, 110.0, 0.0), (20.0, 80.0, 8.0)],
)
def test_one_ball_is_the_tangent_arc_length(radius: float, x: float, y_off: float) -> None:
    s, g = np.array([0.0, 0.0, 20.0]), np.array([200.0, 0.0, 20.0])
    c = np.array([x, y_off, 20.0])
    sp = shortest_path(s, g, c[None], np.array([radius]), inflate_m=1.0)
    assert sp is not None
    exact = _round_one_ball(s, g, c, radius + 1.0)
    assert sp.length_m == pytest.approx(exact, rel=2e-3)
    # the path stays outside the grown ball (to the band's chord sagitta)
    r = np.linalg.norm(sp.points_m - c, axis=1)
    assert r.min() >= (radius + 1.0) * (1.0 - 1e-6)


def test_a_start_inside_the_grown_ball_still_has_a_path() -> None:
    # the goal 1.5 m from the surface, the growth 2 m: that ball is shrunk to leave it outside
    s, g = np.array([0.0, 0.0, 0.0]), np.array([50.0, 0.0, 0.0])
    sp = shortest_path(s, g, np.array([[61.5, 0.0, 0.0]]), np.array([10.0]), inflate_m=2.0)
    assert sp is not None and sp.length_m == pytest.approx(50.0)


def test_a_gap_is_threaded_and_a_closed_wall_is_flown_round() -> None:
    s, g = np.array([0.0, 0.0, 0.0]), np.array([100.0, 0.0, 0.0])
    # two balls with a 4 m gap on the line: straight through
    pair = np.array([[50.0, 7.0, 0.0], [50.0, -7.0, 0.0]])
    sp = shortest_path(s, g, pair, np.array([5.0, 5.0]), inflate_m=0.5)
    assert sp is not None and sp.length_m == pytest.approx(100.0)
    # grown by 2.5 m the gap closes to a crease: the way is over it, at the height where the
    # two grown balls meet above the line (a detour round either ball would be far longer)
    sp = shortest_path(s, g, pair, np.array([5.0, 5.0]), inflate_m=2.5)
    h = math.sqrt(7.5**2 - 7.0**2)
    assert sp is not None
    assert sp.length_m == pytest.approx(2.0 * math.hypot(50.0, h), rel=2e-3)
    assert sp.length_m < _round_one_ball(s, g, np.array([50.0, 0.0, 0.0]), 7.5)


def test_fifty_balls_well_under_a_second() -> None:
    rng = np.random.default_rng(3)
    centres = rng.uniform([30.0, -25.0, 8.0], [175.0, 25.0, 32.0], size=(50, 3))
    radii = rng.uniform(3.0, 9.0, size=50)
    s, g = np.array([0.0, 0.0, 20.0]), np.array([200.0, 0.0, 20.0])
    t0 = time.process_time()
    sp = shortest_path(s, g, centres, radii, inflate_m=1.0)
    took = time.process_time() - t0
    assert sp is not None and 200.0 <= sp.length_m < 230.0
    assert took < 1.0
    # feasible: every sample of the resampled polyline outside every grown ball
    d = np.linalg.norm(sp.points_m[:, None, :] - centres[None], axis=-1) - (radii + 1.0)
    assert d.min() > -0.05
