"""The ideal simulator reproduces the paper's verdicts: plain APF stalls in the collinear
trap, IAPF reaches the target in every paper scenario with no collision."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from companion.core.control import arrived
from companion.core.params import control_params
from companion.core.simulator import SimResult, simulate
from companion.mission import Mission, load_mission

MISSIONS = Path(__file__).resolve().parents[2] / "missions"
PAPER = ("paper_local_minimum", "paper_complex", "paper_random")


@pytest.fixture(scope="module")
def runs() -> dict[tuple[str, str], tuple[Mission, SimResult]]:
    """Each long run once per session of this module."""
    out = {}
    for name in (*PAPER, "demo"):
        m = load_mission(MISSIONS / f"{name}.yaml")
        out[(name, "rotating")] = (m, simulate(m, escape="rotating"))
    for name in ("paper_local_minimum", "paper_complex"):
        m = load_mission(MISSIONS / f"{name}.yaml")
        out[(name, "none")] = (m, simulate(m, escape="none"))
    return out


def test_plain_apf_stalls_in_front_of_the_collinear_obstacle(runs: dict) -> None:
    m, r = runs[("paper_local_minimum", "none")]
    assert not r.reached and r.time_to_goal_s is None
    assert r.stop_reason == "stalled"
    lead = r.trajectory.q_m[-1, r.trajectory.leader]
    ball = m.balls[0]
    assert lead[0] < ball.center_m[0] - ball.radius_m  # stopped short of the ball
    assert abs(lead[1]) < 1e-6 and abs(lead[2] - ball.center_m[2]) < 1e-6  # still on the line
    assert np.linalg.norm(r.trajectory.v_m_s[-1]) < 0.05
    assert int(r.escape_activations.sum()) == 0


def test_plain_apf_is_trapped_in_the_concave_cluster_of_the_complex_field(runs: dict) -> None:
    m, r = runs[("paper_complex", "none")]
    assert not r.reached and r.stop_reason == "stalled" and r.min_clearance_m > 0.0
    lead = r.trajectory.q_m[-1, r.trajectory.leader]
    cup = np.array([b.center_m for b in m.balls[5:]])
    assert np.linalg.norm(lead - cup.mean(axis=0)) < 20.0  # stopped inside the cup


@pytest.mark.parametrize("name", [*PAPER, "demo"])
def test_iapf_reaches_the_target_without_collision(runs: dict, name: str) -> None:
    m, r = runs[(name, "rotating")]
    tr = r.trajectory
    p = control_params(m)
    assert r.reached and r.stop_reason == "arrived"
    assert r.time_to_goal_s is not None and r.time_to_goal_s < m.sim.t_max_s
    assert arrived(p, tr.q_m[-1], tr.v_m_s[-1])
    assert r.min_clearance_m > 0.0  # the vehicle ball never touched an obstacle
    assert r.min_separation_m > m.limits.min_separation_m
    assert np.nanmax(tr.tracking_error_m[-1]) < 0.5
    assert (
        np.linalg.norm(tr.q_m[-1, tr.leader] - np.array(m.target_m)) <= m.tolerances.goal_radius_m
    )


def test_local_minimum_needs_the_rotating_field(runs: dict) -> None:
    _, r = runs[("paper_local_minimum", "rotating")]
    tr = r.trajectory
    assert r.escape_activations[tr.leader] >= 1
    assert tr.escape_active[:, tr.leader].any()


def test_trajectory_contract_shapes_and_sampling(runs: dict) -> None:
    m, r = runs[("demo", "rotating")]
    tr = r.trajectory
    t, n = tr.n_samples, len(m.vehicles)
    assert tr.vehicle_ids == m.vehicle_ids and tr.leader == m.leader_index
    for name in (
        "q_m",
        "v_m_s",
        "u_m_s2",
        "f_attract",
        "f_repulse",
        "f_formation",
        "f_escape",
        "goal_m",
    ):
        assert getattr(tr, name).shape == (t, n, 3), name
    assert tr.escape_active.shape == (t, n) and tr.tracking_error_m.shape == (t, n)
    assert np.isnan(tr.tracking_error_m[:, tr.leader]).all()
    assert np.all(np.diff(tr.t_s) > 0)
    assert np.allclose(np.diff(tr.t_s)[:-1], 1.0 / m.sim.sample_hz, atol=0.011)
    assert np.all(np.linalg.norm(tr.u_m_s2, axis=2) <= m.limits.a_max_m_s2 + 1e-9)
    assert np.all(np.linalg.norm(tr.v_m_s, axis=2) <= m.limits.v_max_m_s + 1e-9)
    assert tr.t_s[-1] == pytest.approx(r.sim_time_s)


def test_simulation_is_deterministic(runs: dict) -> None:
    m, first = runs[("demo", "rotating")]
    again = simulate(m, escape="rotating")
    np.testing.assert_array_equal(first.trajectory.q_m, again.trajectory.q_m)
    assert first.time_to_goal_s == again.time_to_goal_s


@pytest.mark.parametrize(
    ("name", "method"),
    [
        ("paper_local_minimum", "none"),
        ("paper_local_minimum", "rotating"),
        ("paper_complex", "rotating"),
        ("paper_complex", "none"),
    ],
)
def test_file_step_gives_the_same_run_as_a_10_ms_step(runs: dict, name: str, method: str) -> None:
    """The paper files integrate at 20 Hz (split near obstacles); 100 Hz changes nothing."""
    m, coarse = runs[(name, method)]
    assert m.sim.dt_s > 0.01
    fine_m = m.model_copy(update={"sim": m.sim.model_copy(update={"dt_s": 0.01})})
    fine_m._balls = m._balls
    fine = simulate(fine_m, escape=method)
    assert fine.reached == coarse.reached and fine.stop_reason == coarse.stop_reason
    if fine.reached:
        assert coarse.time_to_goal_s == pytest.approx(fine.time_to_goal_s, abs=1.0)
    assert coarse.min_clearance_m == pytest.approx(fine.min_clearance_m, abs=0.15)
    assert coarse.min_separation_m == pytest.approx(fine.min_separation_m, abs=0.3)
    for r in (fine, coarse):
        assert np.nanmax(r.trajectory.tracking_error_m[-1]) < 0.5 or not r.reached
    lead = coarse.trajectory.leader
    np.testing.assert_allclose(
        coarse.trajectory.q_m[-1, lead], fine.trajectory.q_m[-1, lead], atol=1.5
    )


FAR = [
    {"id": "L", "start_m": [0.0, 0.0, 30.0]},
    {"id": "F1", "start_m": [-20.0, -25.0, 30.0]},  # ~21 m from its slot (-8.7, -5)
    {"id": "F2", "start_m": [-8.660254, 5.0, 30.0]},
]


def test_a_follower_far_from_its_slot_assembles_before_the_go_as_on_the_stack() -> None:
    from companion.core.control import tracking_error_series
    from tests.core.helpers import make_mission

    m = make_mission(vehicles=FAR)
    r = simulate(m)
    a = r.assembly
    assert a.assembled and a.duration_s > 5.0  # 21 m at most v_max: it took its time
    assert a.min_separation_m >= m.limits.min_separation_m and a.contacts == 0
    tr = r.trajectory
    # the go starts assembled: the stack's test, tolerances.assemble_m and assemble_speed_m_s
    err0 = tracking_error_series(control_params(m), tr.q_m[:1])[0]
    assert err0[1] <= m.tolerances.assemble_m
    assert np.linalg.norm(tr.q_m[0, 0] - np.array(FAR[0]["start_m"])) <= m.tolerances.assemble_m
    assert np.linalg.norm(tr.v_m_s[0], axis=1).max() <= m.tolerances.assemble_speed_m_s
    assert tr.t_s[0] == 0.0 and r.reached
    # the same mission started in place flies the go the same way, give or take the residue
    placed = simulate(make_mission())
    assert placed.assembly.duration_s == 0.0
    assert r.time_to_goal_s is not None and placed.time_to_goal_s is not None
    assert abs(r.time_to_goal_s - placed.time_to_goal_s) < 0.1 * placed.time_to_goal_s


def test_a_slot_that_cannot_be_reached_is_not_assembled_and_never_goes() -> None:
    from tests.core.helpers import make_mission, mission_dict

    # F1's slot at the start is inside a ball: it can never come within assemble_m of it
    balls = [
        *mission_dict()["obstacles"]["balls"],
        {"center_m": [-8.66, -5.0, 30.0], "radius_m": 4.0},
    ]
    far = [FAR[0], {"id": "F1", "start_m": [-8.66, -15.0, 30.0]}, FAR[2]]
    r = simulate(make_mission(vehicles=far, obstacles={"balls": balls}))
    assert r.stop_reason == "not assembled" and not r.reached and not r.assembly.assembled
    assert r.trajectory.n_samples == 1  # never went
