"""Summary metrics on hand-made trajectories whose answers are known."""

from __future__ import annotations

import numpy as np
import pytest

from companion.report.metrics import (
    Scene,
    active_duration_s,
    compute_summary,
    first_arrival,
    path_length_m,
    rising_edges,
    segment_point_distance,
)
from tests.report.synthetic import detour_swarm, make_trajectory


def _scene(**kw: object) -> Scene:
    defaults: dict[str, object] = {"target_m": np.array([0.0, 0.0, 0.0])}
    defaults.update(kw)
    return Scene(**defaults)  # type: ignore[arg-type]


def test_path_length_of_a_known_polyline() -> None:
    # 3-4-5 legs: (0,0,0) -> (3,0,0) -> (3,4,0) -> (3,4,12)
    pts = np.array([[0, 0, 0], [3, 0, 0], [3, 4, 0], [3, 4, 12]], dtype=float)
    assert path_length_m(pts) == pytest.approx(19.0)
    tr = make_trajectory(pts[:, None, :])
    s = compute_summary(tr, _scene(target_m=np.array([3.0, 4.0, 12.0])))
    assert s["path_length_m"] == pytest.approx(19.0)
    assert s["straight_line_m"] == pytest.approx(13.0)
    assert s["path_length_ratio"] == pytest.approx(19.0 / 13.0)
    assert s["final_distance_to_target_m"] == pytest.approx(0.0)


def test_segment_distance_sees_a_pass_between_samples() -> None:
    d = segment_point_distance(np.array([-5.0, 1.0, 0.0]), np.array([5.0, 1.0, 0.0]), np.zeros(3))
    assert float(d) == pytest.approx(1.0)
    # closest point beyond the segment end: distance to the end point
    d = segment_point_distance(np.array([2.0, 0.0, 0.0]), np.array([5.0, 0.0, 0.0]), np.zeros(3))
    assert float(d) == pytest.approx(2.0)
    # degenerate segment
    d = segment_point_distance(np.array([3.0, 4.0, 0.0]), np.array([3.0, 4.0, 0.0]), np.zeros(3))
    assert float(d) == pytest.approx(5.0)


def test_two_distinct_obstacle_contacts_are_two_collisions() -> None:
    # A vehicle of radius 0.5 weaves in and out of a ball of radius 2 at the origin:
    # clearance at each sample = |y| - 2.5; negative twice, with a clear spell between.
    y = np.array([10.0, 5.0, 2.0, 1.0, 2.0, 5.0, 8.0, 2.2, 5.0, 9.0])
    q = np.stack([np.zeros_like(y), y, np.zeros_like(y)], axis=-1)[:, None, :]
    scene = _scene(
        obstacle_centres_m=np.zeros((1, 3)),
        obstacle_radii_m=np.array([2.0]),
        vehicle_radius_m=0.5,
    )
    s = compute_summary(make_trajectory(q), scene)
    assert s["collisions"] == 2
    assert s["collisions_obstacle"] == 2
    assert s["collisions_vehicle"] == 0
    assert s["min_clearance_m"] == pytest.approx(1.0 - 2.5)
    events = s["collision_events"]
    assert [e["start_s"] for e in events] == [1.0, 6.0]
    assert events[0]["depth_m"] == pytest.approx(1.5)
    assert events[1]["depth_m"] == pytest.approx(0.3)
    assert all(e["kind"] == "obstacle" and e["other"] == 0 for e in events)


def test_a_fly_through_between_two_samples_is_a_collision() -> None:
    # Samples at x = -10 and x = +10, both far outside the ball; the segment crosses it.
    q = np.array([[[-10.0, 0.0, 0.0]], [[10.0, 0.0, 0.0]], [[30.0, 0.0, 0.0]]])
    scene = _scene(obstacle_centres_m=np.zeros((1, 3)), obstacle_radii_m=np.array([3.0]))
    s = compute_summary(make_trajectory(q), scene)
    assert s["collisions"] == 1
    assert s["min_clearance_m"] == pytest.approx(-3.0)


def test_no_obstacles_means_no_clearance() -> None:
    q = np.zeros((3, 1, 3))
    s = compute_summary(make_trajectory(q), _scene())
    assert s["min_clearance_m"] is None
    assert s["collisions"] == 0
    assert s["n_obstacles"] == 0


def test_min_separation_and_vehicle_contacts() -> None:
    # Two vehicles cross each other on parallel lanes 1 m apart, between samples;
    # with min separation 2 m that is one vehicle-vehicle contact.
    t_count = 5
    x = np.array([-20.0, -10.0, 10.0, 20.0, 30.0])
    a = np.stack([x, np.zeros(t_count), np.zeros(t_count)], axis=-1)
    b = np.stack([-x, np.ones(t_count), np.zeros(t_count)], axis=-1)
    c = np.tile([0.0, 100.0, 0.0], (t_count, 1))  # far away third vehicle
    q = np.stack([a, b, c], axis=1)
    s = compute_summary(make_trajectory(q), _scene(min_separation_m=2.0))
    assert s["min_separation_m"] == pytest.approx(1.0)
    assert s["collisions_vehicle"] == 1
    assert s["collisions"] == 1
    (event,) = s["collision_events"]
    assert (event["kind"], event["vehicle"], event["other"]) == ("vehicle", "L", "F1")
    assert event["depth_m"] == pytest.approx(1.0)


def test_exact_minima_from_the_producer_win_when_smaller() -> None:
    q = np.array([[[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]], [[1.0, 0.0, 0.0], [6.0, 0.0, 0.0]]])
    base = make_trajectory(q)
    from dataclasses import replace

    tighter = replace(base, exact_min_separation_m=4.2, exact_min_clearance_m=0.7)
    looser = replace(base, exact_min_separation_m=9.0)
    scene = _scene(
        obstacle_centres_m=np.array([[0.0, 10.0, 0.0]]), obstacle_radii_m=np.array([1.0])
    )
    assert compute_summary(base, scene)["min_separation_m"] == pytest.approx(5.0)
    assert compute_summary(tighter, scene)["min_separation_m"] == pytest.approx(4.2)
    assert compute_summary(tighter, scene)["min_clearance_m"] == pytest.approx(0.7)
    assert compute_summary(looser, scene)["min_separation_m"] == pytest.approx(5.0)


def test_tracking_errors_max_rms_final() -> None:
    # leader NaN; F1 errors 0,3,4 ; F2 errors 1,1,2
    te = np.array([[np.nan, 0.0, 1.0], [np.nan, 3.0, 1.0], [np.nan, 4.0, 2.0]])
    q = np.zeros((3, 3, 3))
    q[:, 1, 1] = 10.0
    q[:, 2, 1] = -10.0
    s = compute_summary(make_trajectory(q, tracking_error_m=te), _scene())
    assert s["max_tracking_error_m"] == pytest.approx(4.0)
    assert s["final_tracking_error_m"] == pytest.approx(4.0)
    assert s["rms_tracking_error_m"] == pytest.approx(np.sqrt((0 + 9 + 16 + 1 + 1 + 4) / 6))
    assert s["tracking_error_by_vehicle"]["F2"] == {
        "max_m": pytest.approx(2.0),
        "rms_m": pytest.approx(np.sqrt(2.0)),
        "final_m": pytest.approx(2.0),
    }


def test_a_lone_leader_has_no_tracking_error() -> None:
    s = compute_summary(make_trajectory(np.zeros((4, 1, 3))), _scene())
    assert s["max_tracking_error_m"] is None
    assert s["final_tracking_error_m"] is None


def test_escape_activations_count_rising_edges_and_durations() -> None:
    t = np.arange(8, dtype=float) * 0.5
    lead = np.array([0, 1, 1, 0, 1, 0, 0, 1], dtype=bool)  # 3 rising edges
    foll = np.array([1, 1, 0, 0, 0, 0, 0, 0], dtype=bool)  # on at the start: 1
    active = np.stack([lead, foll], axis=1)
    assert rising_edges(active).tolist() == [3, 1]
    # on at t_k counts the interval [t_k, t_k+1): lead 0.5+0.5+0.5 (last sample adds 0)
    assert active_duration_s(t, active).tolist() == pytest.approx([1.5, 1.0])
    s = compute_summary(
        make_trajectory(np.zeros((8, 2, 3)) + [[0, 0, 0], [0, 9, 0]], t, escape_active=active),
        _scene(),
    )
    assert s["escape_activations"] == 4
    assert s["escape_activations_leader"] == 3
    assert s["escape_duration_s"] == pytest.approx(2.5)
    assert s["escape_duration_leader_s"] == pytest.approx(1.5)


def test_reached_is_the_first_window_that_arrived_and_the_time_its_start() -> None:
    t = np.arange(8, dtype=float)
    mask = np.array([0, 0, 0, 1, 1, 0, 0, 0], dtype=bool)  # each sample: over the 2 s before
    assert first_arrival(t, mask, window_s=2.0) == 1.0  # the window ending at t=3 began at 1
    assert first_arrival(t, mask, window_s=5.0) == 0.0, "never before the first sample"
    assert first_arrival(t, np.zeros(8, dtype=bool), window_s=2.0) is None

    # a flight that arrives at t=50 s (over the 2 s before), then lands away from the target
    tr = detour_swarm(61)
    arrived = np.zeros(61, dtype=bool)
    arrived[50:60] = True
    target = np.array([200.0, 0.0, 20.0])
    s = compute_summary(tr, _scene(target_m=target), arrived=arrived, window_s=2.0)
    assert s["reached"] is True
    assert s["time_to_goal_s"] == pytest.approx(48.0)
    s = compute_summary(tr, _scene(target_m=target), arrived=np.zeros(61, dtype=bool))
    assert s["reached"] is False
    assert s["time_to_goal_s"] is None


def test_detour_swarm_summary_is_sane() -> None:
    tr = detour_swarm()
    s = compute_summary(tr, _scene(target_m=np.array([200.0, 0.0, 20.0]), min_separation_m=2.0))
    assert s["sim_time_s"] == pytest.approx(60.0)
    assert s["path_length_ratio"] > 1.0
    assert s["collisions"] == 0
    assert s["min_separation_m"] == pytest.approx(10.0, abs=0.5)  # triangle lattice of side 10
    assert s["final_tracking_error_m"] < 1e-3
    assert 0.3 < s["max_tracking_error_m"] <= 0.4 + 1e-9


def test_missing_samples_as_nan_are_skipped_not_propagated() -> None:
    # A merged flight log may lack a vehicle's position for a while (NaN rows).
    q = np.zeros((6, 2, 3))
    q[:, 0, 0] = np.arange(6.0)  # leader moves 1 m per sample
    q[:, 1, 1] = 10.0
    q[2, 1] = np.nan  # follower missing at sample 2
    te = np.full((6, 2), np.nan)
    te[:, 1] = [0.0, 1.0, np.nan, 2.0, 0.5, np.nan]
    scene = _scene(
        target_m=np.array([5.0, 0.0, 0.0]),
        obstacle_centres_m=np.array([[2.5, 5.0, 0.0]]),
        obstacle_radii_m=np.array([1.0]),
    )
    s = compute_summary(make_trajectory(q, tracking_error_m=te), scene)
    assert s["path_length_m"] == pytest.approx(5.0)
    assert s["min_separation_m"] == pytest.approx(10.0)  # first sample
    assert s["min_clearance_m"] == pytest.approx(5.0 - 1.0)  # leader passes under it
    assert s["max_tracking_error_m"] == pytest.approx(2.0)
    assert s["final_tracking_error_m"] is None
    assert s["collisions"] == 0


def test_pruned_obstacle_scan_matches_brute_force() -> None:
    # Random walks among random balls: the bounding-box pruning must not change any answer.
    rng = np.random.default_rng(7)
    q = np.cumsum(rng.normal(scale=1.5, size=(80, 5, 3)), axis=0)
    centres = rng.uniform(-15.0, 15.0, size=(40, 3))
    radii = rng.uniform(0.5, 2.5, size=40)
    scene = _scene(obstacle_centres_m=centres, obstacle_radii_m=radii, vehicle_radius_m=0.3)
    s = compute_summary(make_trajectory(q), scene)

    p0, p1 = q[:-1, :, None, :], q[1:, :, None, :]
    clear = segment_point_distance(p0, p1, centres[None, None]) - radii - 0.3  # (T-1, N, M)
    contact = clear < 0.0
    events = int(contact[0].sum() + (contact[1:] & ~contact[:-1]).sum())
    assert events > 0  # the scene does exercise contacts
    assert s["collisions_obstacle"] == events
    assert s["min_clearance_m"] == pytest.approx(float(clear.min()))


def test_pruned_pair_scan_matches_brute_force() -> None:
    rng = np.random.default_rng(11)
    q = np.cumsum(rng.normal(scale=1.0, size=(60, 12, 3)), axis=0)
    q += rng.uniform(-20.0, 20.0, size=(1, 12, 3))
    q[20:25, 4] = np.nan  # a gap in one vehicle's log
    s = compute_summary(make_trajectory(q), _scene(min_separation_m=3.0))

    i, j = np.triu_indices(12, k=1)
    rel = q[:, i] - q[:, j]
    sep = segment_point_distance(rel[:-1], rel[1:], np.zeros(3))  # (T-1, P), NaN in the gap
    contact = sep < 3.0
    events = int(contact[0].sum() + (contact[1:] & ~contact[:-1]).sum())
    assert events > 0
    assert s["collisions_vehicle"] == events
    assert s["min_separation_m"] == pytest.approx(float(np.nanmin(sep)))


def test_path_ratio_vs_the_lone_vehicle_shortest_path() -> None:
    # no obstacle: the shortest path is the straight line, both ratios agree
    pts = np.array([[0, 0, 0], [3, 0, 0], [3, 4, 0], [3, 4, 12]], dtype=float)
    s = compute_summary(make_trajectory(pts[:, None, :]), _scene(target_m=pts[-1]))
    assert s["shortest_path_m"] == pytest.approx(13.0)
    assert s["path_ratio_vs_shortest"] == pytest.approx(19.0 / 13.0)
    # a ball of radius 4 (grown by 2 x 0.5 m) centred on a 40 m line: two tangents and an arc
    q = np.array([[0.0, 0.0, 0.0], [20.0, 8.0, 0.0], [40.0, 0.0, 0.0]])
    scene = _scene(
        target_m=q[-1],
        obstacle_centres_m=np.array([[20.0, 0.0, 0.0]]),
        obstacle_radii_m=np.array([4.0]),
        vehicle_radius_m=0.5,
    )
    s = compute_summary(make_trajectory(q[:, None, :]), scene)
    a, d = 5.0, 20.0
    exact = 2.0 * np.sqrt(d * d - a * a) + a * (np.pi - 2.0 * np.arccos(a / d))
    assert s["shortest_path_m"] == pytest.approx(exact, rel=2e-3)
    assert s["path_ratio_vs_shortest"] == pytest.approx(s["path_length_m"] / exact, rel=2e-3)
