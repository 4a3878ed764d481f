"""Each force is minus the gradient of its potential, points the right way, vanishes where it should."""

from __future__ import annotations

import numpy as np
import pytest

from companion.core.forces import (
    attraction,
    attraction_potential,
    formation,
    limit_velocity,
    repulsion,
    saturate,
)
from tests.core.helpers import num_grad

RNG = np.random.default_rng(1)
CENTERS = np.array([[0.0, 0.0, 0.0], [12.0, 3.0, -2.0], [-6.0, 9.0, 4.0]])
RADII = np.array([3.0, 2.0, 4.0])
REP = {"k_r": 500.0, "p_o": 8.0, "rho_min": 0.05, "vehicle_radius": 0.5}


@pytest.mark.parametrize("d_star", [3.0, 50.0])  # conic and quadratic regimes
def test_attraction_is_minus_gradient(d_star: float) -> None:
    q = RNG.normal(0.0, 6.0, size=(5, 3))
    goal = RNG.normal(0.0, 6.0, size=(5, 3))
    f = attraction(q, goal, 1.3, d_star)
    g = num_grad(lambda x: float(attraction_potential(x, goal, 1.3, d_star).sum()), q)
    np.testing.assert_allclose(f, -g, rtol=1e-5, atol=1e-6)


def test_attraction_points_to_goal_is_bounded_and_vanishes_there() -> None:
    q = np.array([[100.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    goal = np.zeros((3, 3))
    f = attraction(q, goal, 1.0, 5.0)
    assert f[0, 0] < 0 and np.isclose(np.linalg.norm(f[0]), 5.0)  # conic: k_t d*
    np.testing.assert_allclose(f[1], [-1.0, -1.0, 0.0])
    np.testing.assert_array_equal(f[2], 0.0)


@pytest.mark.parametrize("gnron_n", [0.0, 2.0])
def test_repulsion_is_minus_gradient(gnron_n: float) -> None:
    # vehicles inside the influence range of one or two balls (and clear of every surface)
    q = np.array([[4.5, 0.5, 0.3], [0.2, -5.0, 1.0], [7.0, 2.0, -1.0], [-2.0, 6.0, 0.0]])
    goal = np.array([[30.0, 0.0, 0.0]] * 4)
    kw = dict(REP, goal=goal, gnron_n=gnron_n, gnron_s0=4.0)
    f, _, clearance = repulsion(q, CENTERS, RADII, **kw)  # type: ignore[arg-type]
    assert np.all(clearance > 0.5) and np.all(clearance < REP["p_o"])

    def pot(x: np.ndarray) -> float:
        return float(repulsion(x, CENTERS, RADII, **kw)[1].sum())  # type: ignore[arg-type]

    np.testing.assert_allclose(f, -num_grad(pot, q), rtol=1e-5, atol=1e-7)


def test_repulsion_pushes_away_and_vanishes_beyond_influence() -> None:
    c = np.array([[0.0, 0.0, 0.0]])
    r = np.array([2.0])
    q = np.array([[4.0, 0.0, 0.0], [0.0, -3.0, 0.0], [2.0 + 0.5 + 8.01, 0.0, 0.0]])
    f, pot, clearance = repulsion(q, c, r, **REP)  # type: ignore[arg-type]
    assert f[0, 0] > 0 and np.allclose(f[0, 1:], 0.0)
    assert f[1, 1] < 0 and np.allclose(f[1, [0, 2]], 0.0)
    np.testing.assert_array_equal(f[2], 0.0)
    assert pot[2] == 0.0
    np.testing.assert_allclose(clearance, [1.5, 0.5, np.inf])  # inf: nothing within P_o


def test_repulsion_is_finite_inside_a_ball() -> None:
    q = np.array([[0.5, 0.0, 0.0]])  # inside: clamped at rho_min, still pushes outward
    f, _, clearance = repulsion(q, CENTERS[:1], RADII[:1], **REP)  # type: ignore[arg-type]
    assert clearance[0] < 0 and np.all(np.isfinite(f)) and f[0, 0] > 0


def test_gnron_keeps_goal_near_obstacle_an_equilibrium() -> None:
    # goal 1 m from the surface: plain Khatib pushes the vehicle off it, GNRON does not
    c, r = np.array([[0.0, 0.0, 0.0]]), np.array([3.0])
    goal = np.array([[4.5, 0.0, 0.0]])
    q = goal.copy()
    plain, _, _ = repulsion(q, c, r, **REP)  # type: ignore[arg-type]
    gn, _, _ = repulsion(q, c, r, **REP, goal=goal, gnron_n=2.0, gnron_s0=3.0)  # type: ignore[arg-type]
    assert np.linalg.norm(plain) > 1.0
    np.testing.assert_allclose(gn, 0.0, atol=1e-12)


def test_formation_is_minus_gradient_with_per_pair_distances() -> None:
    q = RNG.normal(0.0, 8.0, size=(5, 3))
    offs = RNG.normal(0.0, 8.0, size=(5, 3))
    d = np.linalg.norm(offs[:, None] - offs[None], axis=2)
    edges = np.ones((5, 5), dtype=bool)
    np.fill_diagonal(edges, False)
    edges[0, 3] = edges[3, 0] = False
    f, _, _ = formation(q, edges, d, 10.0)

    def pot(x: np.ndarray) -> float:  # each pair counted once: 1/2 sum_i sum_j U_ij
        return 0.5 * float(formation(x, edges, d, 10.0)[1].sum())

    np.testing.assert_allclose(f, -num_grad(pot, q), rtol=1e-5, atol=1e-6)


def test_formation_attracts_far_repels_near_zero_at_desired() -> None:
    edges = np.array([[False, True], [True, False]])
    d = np.array([[0.0, 10.0], [10.0, 0.0]])
    for gap, sign in ((20.0, 1.0), (5.0, -1.0), (10.0, 0.0)):
        q = np.array([[0.0, 0.0, 0.0], [gap, 0.0, 0.0]])
        f, pot, nearest = formation(q, edges, d, 10.0)
        assert np.sign(f[0, 0]) == sign and np.allclose(f[0], -f[1])
        assert nearest[0] == gap
        if sign == 0.0:
            np.testing.assert_allclose(pot, 0.0, atol=1e-12)


def test_faded_formation_keeps_the_short_range_push_in_full_strength_order() -> None:
    """Near the target the pull and the spacing push fade; inside keep_m the push stays, is
    continuous at keep_m, and grows without bound like the unfaded push as the pair closes."""
    edges = np.array([[False, True], [True, False]])
    d = np.array([[0.0, 10.0], [10.0, 0.0]])
    keep = np.array([[0.0, 5.0], [5.0, 0.0]])

    def push(gap: float, fade: float) -> float:
        q = np.array([[0.0, 0.0, 0.0], [gap, 0.0, 0.0]])
        return -float(formation(q, edges, d, 10.0, fade=fade, keep_m=keep)[0][0, 0])

    assert push(20.0, 0.0) == 0.0  # no pull once faded out
    assert push(7.0, 0.0) == 0.0  # no spacing push beyond keep_m
    assert push(20.0, 0.5) == pytest.approx(0.5 * push(20.0, 1.0))
    assert push(5.0 - 1e-6, 0.0) == pytest.approx(0.0, abs=1e-4)  # continuous at keep_m
    gaps = [4.0, 3.0, 2.0, 1.0, 0.5]
    faded = [push(g, 0.0) for g in gaps]
    assert all(a < b for a, b in zip(faded, faded[1:], strict=False))  # grows as it closes
    for g in gaps:  # the same unbounded 1/r^2 barrier, shifted by a constant
        full = push(g, 1.0)
        assert full - faded[gaps.index(g)] == pytest.approx(10.0 * (100.0 / 25.0 - 1.0))
    assert push(0.5, 0.0) > 1000.0


def test_saturation_keeps_direction_and_bounds_norm() -> None:
    x = np.array([[3.0, 4.0, 12.0], [0.1, -0.2, 0.0], [0.0, 0.0, 0.0]])
    s = saturate(x, 2.0)
    np.testing.assert_allclose(np.linalg.norm(s[0]), 2.0)
    np.testing.assert_allclose(s[0] / np.linalg.norm(s[0]), x[0] / np.linalg.norm(x[0]))
    np.testing.assert_array_equal(s[1:], x[1:])


def test_velocity_limit_scales_whole_vector() -> None:
    v = np.array([[6.0, 0.0, 8.0], [1.0, 1.0, -3.0], [1.0, 2.0, 0.5]])
    out = limit_velocity(v, 5.0, 2.0, 1.5)
    for row, orig in zip(out, v, strict=True):
        assert (
            np.linalg.norm(row) <= 5.0 + 1e-12 and row[2] <= 2.0 + 1e-12 and row[2] >= -1.5 - 1e-12
        )
        np.testing.assert_allclose(np.cross(row, orig), 0.0, atol=1e-12)  # same direction
    np.testing.assert_allclose(out[0], v[0] * 0.25)  # climb-limited: 8 -> 2
    np.testing.assert_array_equal(out[2], v[2])


def test_repulsion_pruning_matches_all_pairs() -> None:
    # 200 balls (the sweep-pruned path) against a plain sum over every pair
    rng = np.random.default_rng(7)
    centers = rng.uniform(-60.0, 60.0, size=(200, 3))
    radii = rng.uniform(0.5, 3.0, size=200)
    q = rng.uniform(-60.0, 60.0, size=(40, 3))
    f, pot, clearance = repulsion(q, centers, radii, **REP)  # type: ignore[arg-type]
    diff = q[:, None, :] - centers[None, :, :]
    dist = np.linalg.norm(diff, axis=2)
    rho = dist - radii[None, :] - REP["vehicle_radius"]
    rc = np.maximum(rho, REP["rho_min"])
    mag = np.where(rho <= REP["p_o"], REP["k_r"] * (1 / rc - 1 / REP["p_o"]) / rc**2, 0.0)
    expect = np.einsum("nm,nmk->nk", mag / dist, diff)
    np.testing.assert_allclose(f, expect, rtol=1e-10, atol=1e-12)
    near = rho <= REP["p_o"]
    assert near.any(axis=1).sum() > 10 and not near.all()
    np.testing.assert_allclose(clearance, np.where(near, rho, np.inf).min(axis=1))
    assert np.all((pot > 0) == near.any(axis=1))


def test_cell_index_lists_every_ball_within_reach() -> None:
    from companion.core.grid import build_grid, candidate_pairs

    rng = np.random.default_rng(11)
    centers = rng.uniform([-100, -20, 0], [100, 20, 60], size=(300, 3))
    reach = 9.0
    grid, order = build_grid(centers, reach)
    c = centers[order]
    q = rng.uniform([-130, -50, -10], [130, 50, 70], size=(80, 3))  # some outside the grid
    rows, cols = candidate_pairs(grid, q)
    assert np.all(np.diff(rows) >= 0)
    listed = set(zip(rows.tolist(), cols.tolist(), strict=True))
    assert len(listed) == rows.size  # no duplicates
    a0, a1 = grid.axes
    d2 = np.hypot(q[:, None, a0] - c[None, :, a0], q[:, None, a1] - c[None, :, a1])
    needed = {(int(i), int(j)) for i, j in zip(*np.nonzero(d2 <= reach), strict=True)}
    assert needed and needed <= listed
    assert len(listed) < 0.5 * q.shape[0] * c.shape[0]  # and it does prune
