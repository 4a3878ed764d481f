"""Swarm-level deadlock: a formation held static away from its goal is detected whoever holds
it back, and escapes (issue 11: 20 vehicles, one ball on the line)."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from companion.core import EscapeState, control_params, control_step
from companion.core.simulator import simulate
from companion.mission import parse_mission
from tests.core.helpers import make_mission

BASE = Path(__file__).resolve().parents[2] / "missions" / "paper_local_minimum.yaml"


def lattice_on_the_line(count: int, radius_m: float, x_m: float) -> dict[str, Any]:
    """``count`` vehicles on a triangular lattice of side 10, one ball on the start-target line."""
    d: dict[str, Any] = copy.deepcopy(yaml.safe_load(BASE.read_text(encoding="utf-8")))
    d["name"] = f"lattice{count}_r{radius_m:g}_x{x_m:g}"
    d["vehicles"] = [{"id": "L", "start_m": [0.0, 0.0, 30.0]}]
    d["formation"] = {"lattice": {"count": count, "side_m": 10.0}}
    d["target_m"] = [200.0, 0.0, 30.0]
    d["obstacles"] = {"balls": [{"center_m": [x_m, 0.0, 30.0], "radius_m": radius_m}]}
    d["limits"].pop("geofence")
    d["sim"] = {"dt_s": 0.05, "t_max_s": 300.0}
    return d


@pytest.mark.parametrize(
    ("count", "radius_m", "x_m"),
    [(20, 10.0, 100.0), (20, 5.0, 60.0), (21, 10.0, 100.0), (12, 10.0, 100.0)],
)
def test_large_formation_passes_one_ball_on_the_line(
    count: int, radius_m: float, x_m: float
) -> None:
    """Before: the leader passed the ball and stopped for good, two followers pinned against it
    (1-3 m off their slots, under follower_min_error_m); it ran to t_max."""
    m = parse_mission(lattice_on_the_line(count, radius_m, x_m))
    res = simulate(m)
    assert res.reached, (res.stop_reason, res.sim_time_s)
    assert res.min_clearance_m > 0.0
    assert res.min_separation_m > m.limits.min_separation_m
    err = res.trajectory.tracking_error_m[-1]
    assert np.nanmax(err) <= m.tolerances.slot_tolerance_m


def test_leader_held_only_by_its_followers_escapes_sideways() -> None:
    """No obstacle near the leader: its followers, held far behind, pull it back against the
    goal. Once it has made no progress for a window, its field fires, perpendicular to the
    pull, and the followers turn about the same (shared) axis."""
    p = control_params(make_mission(obstacles={"balls": []}))
    q = np.array([[50.0, 0.0, 30.0], [25.0, -5.0, 30.0], [25.0, 5.0, 30.0]])
    esc = EscapeState.initial(p.n)
    fired = None
    for k in range(800):
        out = control_step(p, q, np.zeros_like(q), k * 0.01, esc)
        esc = out.escape
        if fired is None and esc.active[p.leader]:
            fired = out
    assert fired is not None
    pull = fired.f_formation[p.leader]
    assert float(pull @ (p.target_m - q[p.leader])) < 0.0  # the pull opposes the goal
    fe = fired.f_escape[p.leader]
    assert np.linalg.norm(fe) > 0.1
    assert abs(float(fe @ pull)) < 1e-6 * np.linalg.norm(fe) * np.linalg.norm(pull)
    assert np.linalg.norm(esc.axis[p.leader]) == pytest.approx(1.0)


def test_leader_pulled_but_progressing_does_not_escape() -> None:
    """A formation that lags but moves (progress every window) keeps its field off."""
    p = control_params(make_mission(obstacles={"balls": []}))
    q = np.array([[50.0, 0.0, 30.0], [25.0, -5.0, 30.0], [25.0, 5.0, 30.0]])
    esc = EscapeState.initial(p.n)
    for k in range(800):
        qk = q + np.array([k * 0.01 * 1.0, 0.0, 0.0])  # 1 m/s towards the target
        out = control_step(p, qk, np.tile([1.0, 0.0, 0.0], (3, 1)), k * 0.01, esc)
        esc = out.escape
        assert not esc.active.any()


def _shell(center: tuple[float, float, float], radius_m: float) -> list[dict[str, Any]]:
    """Balls of radius 6 on a sphere round ``center``, overlapping: no way in."""
    balls = []
    for el in np.radians([-90, -60, -30, 0, 30, 60, 90]):
        n_az = max(1, round(12 * np.cos(el)))
        for az in np.linspace(0, 2 * np.pi, n_az, endpoint=False):
            c = np.asarray(center) + radius_m * np.array(
                [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]
            )
            balls.append({"center_m": [float(x) for x in c], "radius_m": 6.0})
    return balls


def test_a_swarm_that_cannot_progress_ends_stalled_before_t_max() -> None:
    """The target sits inside a closed shell of balls: the rotating field would circle it for
    ever; the run ends 'stalled' once the swarm's residual has not dropped for give_up_s."""
    m = make_mission(
        target_m=[100.0, 0.0, 60.0],
        obstacles={"balls": _shell((100.0, 0.0, 60.0), 14.0)},
        sim={"dt_s": 0.05, "t_max_s": 600.0, "give_up_s": 60.0},
    )
    res = simulate(m)
    assert not res.reached
    assert res.stop_reason == "stalled"
    assert res.sim_time_s < 400.0
    assert res.min_clearance_m > 0.0


@pytest.mark.parametrize(
    "ball",
    [
        {"center_m": [182.679492, 0.0, 30.0], "radius_m": 4.0},  # F4's final slot at its centre
        {"center_m": [191.339746, -5.0, 30.0], "radius_m": 3.0},  # F1's final slot at its centre
    ],
    ids=["slot_F4_in_ball", "slot_F1_in_ball"],
)
def test_final_formation_overlapping_a_ball_settles_without_orbiting(ball: dict[str, Any]) -> None:
    """Issue 11: with the final formation overlapping a ball the rotating fields fired 58-68
    times and the followers orbited for 200 s. Now the leader holds the target, the held-off
    followers settle at their nearest free points and the run says so."""
    from companion.report.simrun import run_simulation
    from companion.report.writer import build_summary

    d: dict[str, Any] = copy.deepcopy(yaml.safe_load(BASE.read_text(encoding="utf-8")))
    d["target_m"] = [200.0, 0.0, 30.0]
    d["obstacles"] = {"balls": [ball]}
    d["limits"].pop("geofence")
    d["sim"] = {"dt_s": 0.05, "t_max_s": 300.0}
    run = run_simulation(parse_mission(d), "rotating")
    s = build_summary(run.mission, run.trajectory, wall_time_s=1.0, **run.report_fields())
    assert s["reached"] and s["collisions"] == 0
    assert s["escape_activations"] <= 6
    assert s["sim_time_s"] < 120.0
    assert s["final_distance_to_target_m"] <= 1.0
    assert s["obstructed_slots"] and not s["strict_reached"]
    for entry in s["obstructed"]:
        assert entry["residual_m"] <= entry["allowed_m"] + 0.5 + 1e-9


def test_a_follower_on_the_wrong_side_of_a_ball_is_not_excused_and_the_run_ends() -> None:
    """A ball between the front slots, F1's slot 0.2 m inside its reach: F1's nearest free
    point is on the slot's side (radially out), so F1 held on the far side, 14 m from its slot,
    does not count as obstructed (before: "inside a ball, the vehicle's side" excused it). The
    run does not orbit either: it ends "stalled", before t_max, saying so."""
    from companion.report.simrun import run_simulation
    from companion.report.writer import build_summary

    d: dict[str, Any] = copy.deepcopy(yaml.safe_load(BASE.read_text(encoding="utf-8")))
    d["target_m"] = [200.0, 0.0, 30.0]
    d["obstacles"] = {"balls": [{"center_m": [190.0, 0.0, 30.0], "radius_m": 5.0}]}
    d["limits"].pop("geofence")
    d["sim"] = {"dt_s": 0.05, "t_max_s": 300.0}
    run = run_simulation(parse_mission(d), "rotating")
    s = build_summary(run.mission, run.trajectory, wall_time_s=1.0, **run.report_fields())
    assert s["stop_reason"] == "stalled" and not s["reached"] and not s["strict_reached"]
    assert s["sim_time_s"] < 200.0 and s["escape_activations"] <= 6 and s["collisions"] == 0
    assert s["final_distance_to_target_m"] <= 1.0
    assert "F1" not in s["obstructed_slots"]
    assert s["tracking_error_by_vehicle"]["F1"]["final_m"] > 10.0
