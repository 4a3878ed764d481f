"""The ideal simulator's wind and drift (sim.faults, companion/core/disturbance.py): a steady
wind is rejected as an autopilot's velocity integrator does, gusts move the vehicles (seeded),
and with drift the law sees estimates while the verdict on collisions is the truth's."""

from __future__ import annotations

import numpy as np
import pytest

from companion.core.disturbance import WIND_PUSH_PER_S, Disturbance
from companion.core.simulator import simulate
from tests.core.helpers import make_mission

SIM = {"dt_s": 0.05, "t_max_s": 150.0}


def _run(seed: int = 0, **faults: float):  # type: ignore[no-untyped-def]
    return simulate(make_mission(sim={**SIM, "faults": faults, "seed": seed}))


def test_the_wind_blows_from_where_it_is_said_to() -> None:
    d = Disturbance(2, wind_m_s=10.0, wind_from_deg=270.0, gust_m_s=0.0, pos_drift_m=0.0, seed=0)
    np.testing.assert_allclose(d.wind(), [[10.0, 0.0, 0.0]] * 2, atol=1e-12)  # from the west
    d = Disturbance(1, wind_m_s=4.0, wind_from_deg=0.0, gust_m_s=0.0, pos_drift_m=0.0, seed=0)
    np.testing.assert_allclose(d.wind(), [[0.0, -4.0, 0.0]], atol=1e-12)  # from the north
    # hovering before: the steady wind's push is already integrated away
    np.testing.assert_allclose(d.push(), 0.0, atol=1e-12)
    d.mean = np.array([0.0, 0.0, 0.0])  # the wind drops: the integrator now pushes back
    np.testing.assert_allclose(d.push(), [[0.0, 1.2, 0.0]], atol=1e-12)
    for _ in range(200):
        d.advance(0.05)
    assert float(np.abs(d.push()).max()) < 0.02 * 4.0 * WIND_PUSH_PER_S


def test_a_steady_wind_leaves_the_flight_as_it_was() -> None:
    calm, windy = _run(), _run(wind_m_s=12.0, wind_from_deg=200.0)
    assert windy.reached and windy.time_to_goal_s == calm.time_to_goal_s
    np.testing.assert_allclose(windy.trajectory.q_m, calm.trajectory.q_m, atol=1e-9)


def test_gusts_move_the_vehicles_by_their_seed() -> None:
    calm = _run()
    a, b, c = (_run(seed, wind_m_s=6.0, gust_m_s=2.0) for seed in (1, 1, 2))
    assert a.reached and a.contacts == 0 and a.min_clearance_m > 0.0
    np.testing.assert_array_equal(a.trajectory.q_m, b.trajectory.q_m)  # same seed, same flight
    n = min(len(a.trajectory.t_s), len(c.trajectory.t_s), len(calm.trajectory.t_s))
    assert float(np.abs(a.trajectory.q_m[:n] - c.trajectory.q_m[:n]).max()) > 0.1
    assert float(np.abs(a.trajectory.q_m[:n] - calm.trajectory.q_m[:n]).max()) > 0.1


def test_with_drift_the_log_is_the_estimate_and_the_separation_the_truths() -> None:
    r = _run(3, pos_drift_m=1.5)
    assert _run().truth_q_m is None and r.truth_q_m is not None
    q = r.truth_q_m  # the true positions, sampled
    assert q.shape == r.trajectory.q_m.shape
    off = np.linalg.norm(r.trajectory.q_m - q, axis=-1)  # the log holds the estimates
    assert 0.1 < float(off.mean()) < 4.0 * 1.5
    pairs = [
        float(np.linalg.norm(q[:, i] - q[:, j], axis=-1).min())
        for i in range(q.shape[1])
        for j in range(i)
    ]
    # measured at every step on the truth: never above what the samples show
    assert r.min_separation_m <= min(pairs) + 1e-9
    m = make_mission(sim={**SIM, "faults": {"pos_drift_m": 1.5}, "seed": 3})
    (ball,) = m.balls
    gap = np.linalg.norm(q - np.array(ball.center_m), axis=-1) - ball.radius_m
    assert r.min_clearance_m <= float(gap.min()) - m.limits.vehicle_radius_m + 1e-9
    assert r.min_clearance_m == pytest.approx(float(gap.min()) - 0.5, abs=0.3)
