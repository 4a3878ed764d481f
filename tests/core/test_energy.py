"""Eq. 18 does not increase along simulated runs where the closed loop is truly dissipative.

The full leader-follower law is NOT a gradient system: a follower is pulled to a slot that
moves with the leader, and the leader feels no reaction to that pull; relative damping
-k_d (v_i - v_L) can also inject energy while the leader brakes. So the property is tested
where it holds: (1) a leader alone (attraction + repulsion + absolute damping), run through the
real simulator; (2) a swarm with FROZEN goals and ABSOLUTE damping, where u = -grad V - k_d v
and dV/dt = -k_d sum |v|^2 <= 0. Limits are set high so saturation (which breaks the
argument) never acts; the escape field is off. Tolerance: the symplectic Euler energy error.
"""

from __future__ import annotations

import numpy as np

from companion.core import control_params, energy
from companion.core.forces import attraction, formation, repulsion
from companion.core.simulator import simulate
from tests.core.helpers import make_mission

HIGH_LIMITS = {
    "v_max_m_s": 100.0,
    "a_max_m_s2": 1000.0,
    "climb_m_s": 100.0,
    "descent_m_s": 100.0,
}


def test_energy_non_increasing_leader_alone_past_an_obstacle() -> None:
    m = make_mission(
        vehicles=[{"id": "L", "start_m": [0.0, 0.0, 30.0]}],
        formation={"slots": []},
        obstacles={"balls": [{"center_m": [45.0, 6.0, 30.0], "radius_m": 8.0}]},
        limits=HIGH_LIMITS,
        escape={"method": "none"},
        sim={"t_max_s": 60.0},
    )
    res = simulate(m)
    e = res.trajectory.energy
    assert np.all(np.isfinite(e)) and e[0] > 100.0
    assert res.min_clearance_m < m.gains.p_o_m  # it did pass through the repulsive zone
    assert np.max(np.diff(e)) <= 1e-3 * e[0]
    assert e[-1] < 0.01 * e[0]


def test_energy_non_increasing_swarm_with_frozen_goals_absolute_damping() -> None:
    m = make_mission(limits=HIGH_LIMITS)
    p = control_params(m)
    q = np.array([[0.0, 0.0, 30.0], [-6.0, -9.0, 33.0], [-12.0, 7.0, 28.0]])
    v = np.zeros_like(q)
    goal = np.array([[60.0, 14.0, 30.0], [52.0, 9.0, 30.0], [52.0, 19.0, 30.0]])
    dt = 0.005
    energies = [energy(p, q, v, goal=goal)]
    rep = {
        "k_r": p.k_r,
        "p_o": p.p_o_m,
        "rho_min": p.rho_min_m,
        "vehicle_radius": p.vehicle_radius_m,
    }
    for _ in range(6000):
        f = attraction(q, goal, p.k_t, p.d_star_m)
        f += repulsion(q, p.centers_m, p.radii_m, **rep)[0]  # type: ignore[arg-type]
        f += formation(q, p.adjacency, p.d_des_m, p.k_a, with_potential=False)[0]
        v = v + (f - p.k_d * v) * dt
        q = q + v * dt
        energies.append(energy(p, q, v, goal=goal))
    e = np.array(energies)
    assert np.max(np.diff(e)) <= 1e-3 * e[0]
    assert e[-1] < 0.5 * e[0]


def test_energy_series_matches_pointwise_energy() -> None:
    from companion.core.control import energy_series

    m = make_mission(sim={"t_max_s": 8.0})
    p = control_params(m)
    tr = simulate(m).trajectory
    pointwise = [energy(p, q, v) for q, v in zip(tr.q_m, tr.v_m_s, strict=True)]
    np.testing.assert_allclose(energy_series(p, tr.q_m, tr.v_m_s), pointwise, rtol=1e-12)
    np.testing.assert_allclose(tr.energy, pointwise, rtol=1e-12)
