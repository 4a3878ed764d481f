"""Collision avoidance between every pair of vehicles, range-limited graphs, lattices."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from companion.core import control_params, energy
from companion.core.control import control_step
from companion.core.forces import avoidance, close_pairs
from companion.core.neighbourhood import (
    LISTEN_UPDATE_S,
    avoidance_reach_m,
    listen_radius_m,
    near_vehicles,
)
from companion.core.simulator import simulate
from companion.core.types import EscapeState
from companion.errors import MissionError
from companion.mission import load_mission, parse_mission
from tests.core.helpers import make_mission, mission_dict, num_grad

LATTICE_50 = Path(__file__).resolve().parents[2] / "missions" / "lattice_50.yaml"


def _pair_min(q: np.ndarray) -> float:
    """Smallest distance between any two vehicles over a sampled (T, N, 3) run [m]."""
    d = np.linalg.norm(q[:, :, None, :] - q[:, None, :, :], axis=-1)
    n = q.shape[1]
    d[:, np.arange(n), np.arange(n)] = np.inf
    return float(d.min())


def test_avoidance_is_minus_gradient_and_pushes_apart() -> None:
    q = np.array([[0.0, 0.0, 30.0], [2.1, 0.4, 30.3], [4.0, -1.0, 29.0], [30.0, 0.0, 30.0]])
    rng = np.full((4, 4), 3.0)
    np.fill_diagonal(rng, 0.0)
    kw: dict[str, Any] = {"k_v": 200.0, "scan_m": 4.0, "vehicle_radius": 0.5, "rho_min": 0.05}
    f, pot, nearest = avoidance(q, rng, **kw)
    g = num_grad(lambda x: 0.5 * float(avoidance(x.reshape(4, 3), rng, **kw)[1].sum()), q)
    np.testing.assert_allclose(f, -g, rtol=1e-5, atol=1e-6)
    assert float(f[0] @ (q[0] - q[1])) > 0.0  # 0 is pushed away from 1
    np.testing.assert_array_equal(f[3], 0.0)  # far away: nothing
    assert nearest[0] == pytest.approx(float(np.linalg.norm(q[0] - q[1])))
    assert np.isinf(nearest[3])
    rng[0, 1] = rng[1, 0] = 0.0  # a pair with no range feels nothing of each other
    f2, _, _ = avoidance(q, rng, **kw)
    assert float(np.linalg.norm(f2[0] - f[0])) > 1.0


def test_a_deaf_pair_pushes_one_way_only() -> None:
    """``deaf[i, j]``: i has the right of way over j (j is pushed as before, i not at all by j;
    i still feels everyone else)."""
    q = np.array([[0.0, 0.0, 30.0], [2.1, 0.4, 30.3], [-2.0, 0.5, 30.0]])
    rng = np.full((3, 3), 3.0)
    np.fill_diagonal(rng, 0.0)
    kw: dict[str, Any] = {"k_v": 200.0, "scan_m": 4.0, "vehicle_radius": 0.5, "rho_min": 0.05}
    both, _, _ = avoidance(q, rng, **kw)
    deaf = np.zeros((3, 3), dtype=bool)
    deaf[0, 1] = True
    one, _, _ = avoidance(q, rng, deaf=deaf, **kw)
    np.testing.assert_array_equal(one[1], both[1])  # 1 still avoids 0
    alone = np.delete(q, 1, axis=0)  # what 0 feels without 1 at all
    without, _, _ = avoidance(alone, np.delete(np.delete(rng, 1, 0), 1, 1), **kw)
    np.testing.assert_allclose(one[0], without[0])
    assert float(np.linalg.norm(one[0] - both[0])) > 1.0


def test_close_pairs_from_the_cell_index_list_every_close_pair() -> None:
    q = np.random.default_rng(3).uniform([0, 0, 20], [300, 300, 40], size=(400, 3))
    i, j = close_pairs(q, 12.0)
    got = {(int(a), int(b)) for a, b in zip(i, j, strict=True)}
    d = np.linalg.norm(q[:, None] - q[None], axis=-1)
    want = {(a, b) for a, b in zip(*np.nonzero(np.triu(d < 12.0, 1)), strict=True)}
    assert want <= got
    assert len(got) < 400 * 399 // 4  # pruned


def test_every_pair_repels_only_inside_its_range() -> None:
    """Every pair, neighbours or not (near the target the formation forces fade out), has a
    range that stops short of its slot distance: a formation on its slots feels none."""
    p = control_params(make_mission(graph={"kind": "leader_star"}))
    assert p.avoid_range_m[1, 2] == pytest.approx(min(4.0, 10.0 - 1.0))
    assert p.avoid_range_m[0, 1] == pytest.approx(4.0)
    assert not p.avoid_range_m.diagonal().any()
    tight = control_params(
        make_mission(
            formation={
                "slots": [
                    {"vehicle": "F1", "offset_m": [-3.0, 0.0, 0.0]},
                    {"vehicle": "F2", "offset_m": [-6.0, 0.0, 0.0]},
                ]
            }
        )
    )
    assert tight.avoid_range_m[0, 1] == pytest.approx(3.0 - 1.0)
    q = tight.target_m + tight.offsets_m
    f, _, _ = avoidance(
        q,
        tight.avoid_range_m,
        k_v=tight.k_v,
        scan_m=tight.avoid_scan_m,
        vehicle_radius=0.5,
        rho_min=0.05,
    )
    np.testing.assert_allclose(f, 0.0, atol=1e-12)


def _crossing(k_v: float) -> dict[str, Any]:
    """leader_star, each follower starting near the other's slot: their paths cross, head on
    at full speed (the barrier must start braking early enough: a_max bounds the command)."""
    return mission_dict(
        vehicles=[
            {"id": "L", "start_m": [0.0, 0.0, 30.0]},
            {"id": "F1", "start_m": [-8.660254, 5.0, 30.0]},
            {"id": "F2", "start_m": [-8.160254, -5.0, 30.0]},
        ],
        target_m=[60.0, 0.0, 30.0],
        obstacles={"balls": []},
        graph={"kind": "leader_star"},
        gains={"k_v": k_v},
        sim={"dt_s": 0.02, "t_max_s": 60.0},
    )


def test_followers_that_are_not_neighbours_no_longer_collide() -> None:
    # they cross in the assembly, before the go (as on the stack): its minimum is every pair's
    blind = simulate(parse_mission(_crossing(0.0)))
    assert blind.assembly.min_separation_m < 1.0  # they fly through each other
    assert blind.assembly.contacts >= 1
    res = simulate(parse_mission(_crossing(200.0)))
    assert res.reached and res.assembly.duration_s > 0.0
    assert res.assembly.min_separation_m > 2.0 and res.assembly.contacts == 0
    assert res.min_separation_m > 2.0
    assert _pair_min(res.trajectory.q_m) >= res.min_separation_m - 1e-9


def test_energy_with_avoidance_matches_its_gradient() -> None:
    m = parse_mission(_crossing(200.0))
    p = control_params(m)
    q = np.array([[0.0, 0.0, 30.0], [-8.0, 0.9, 30.0], [-8.3, -1.1, 30.2]])
    goal = np.array([[60.0, 0.0, 30.0], [-8.0, -5.0, 30.0], [-8.0, 5.0, 30.0]])
    v = np.zeros_like(q)
    from companion.core.control import _avoid

    f_v, _, _ = _avoid(p, q, None)
    full = num_grad(lambda x: energy(p, x, v, goal=goal), q)
    p0 = control_params(parse_mission(_crossing(0.0)))
    base = num_grad(lambda x: energy(p0, x, v, goal=goal), q)
    np.testing.assert_allclose(-(full - base), f_v, rtol=1e-4, atol=1e-5)


# ---------------------------------------------------------------- range-limited graphs


def _lattice_dict(**graph: Any) -> dict[str, Any]:
    d: dict[str, Any] = yaml.safe_load(LATTICE_50.read_text(encoding="utf-8"))
    if graph:
        d["graph"] = graph
    return d


def test_range_limited_graphs_keep_the_degree_flat() -> None:
    """A follower's degree is bounded by the graph, not by the swarm size: radius 8.5 on a
    side-8 lattice joins the (at most 6) lattice neighbours; nearest k joins at most 2k."""
    for graph, bound in (
        ({"kind": "radius", "radius_m": 8.5}, 6),
        ({"kind": "nearest", "k": 6}, 12),
    ):
        for count in (12, 50):
            d = _lattice_dict(**graph)
            d["formation"]["lattice"]["count"] = count
            p = control_params(parse_mission(d))
            adj = p.adjacency.copy()
            assert adj[p.leader].sum() == p.n - 1  # every follower hears the leader
            adj[p.leader, :] = adj[:, p.leader] = False
            assert adj.sum(axis=1).max() <= bound
            assert (p.adjacency == p.adjacency.T).all() and not p.adjacency.diagonal().any()
            if graph["kind"] == "radius":
                np.testing.assert_allclose(p.d_des_m[adj], 8.0, atol=1e-5)


@pytest.mark.parametrize(
    "graph",
    [{}, {"kind": "leader_star"}, {"kind": "radius", "radius_m": 8.5}, {"kind": "complete"}],
    ids=["nearest6", "leader_star", "radius", "complete"],
)
def test_lattice_50_flies_without_collision_whatever_its_graph(graph: dict[str, Any]) -> None:
    m = parse_mission(_lattice_dict(**graph))
    assert len(m.vehicles) == 50
    res = simulate(m)
    assert res.reached
    assert res.min_clearance_m > 0.0
    assert res.min_separation_m > m.limits.min_separation_m
    assert _pair_min(res.trajectory.q_m) > m.limits.min_separation_m


# ---------------------------------------------------------------- lattice generator


def test_lattice_file_expands_into_vehicles_and_slots() -> None:
    m = load_mission(LATTICE_50)
    assert m.formation.lattice is None
    assert m.vehicle_ids[:3] == ("L", "F1", "F2") and m.vehicle_ids[-1] == "F49"
    p = control_params(m)
    # followers start at their slots; every slot has a neighbour at exactly the side
    starts = np.array([v.start_m for v in m.vehicles])
    np.testing.assert_allclose(starts - starts[p.leader], p.offsets_m, atol=1e-5)
    d = p.d_des_m + np.diag(np.full(p.n, np.inf))
    np.testing.assert_allclose(d.min(axis=1), 8.0, atol=1e-5)
    # the expanded mission is an ordinary one: dumping and loading it gives the same mission
    again = parse_mission(m.model_dump(mode="json"))
    assert again.vehicles == m.vehicles and again.formation == m.formation


def test_square_lattice_puts_the_leader_in_the_front_row() -> None:
    d = mission_dict(
        vehicles=[{"id": "L", "start_m": [0.0, 0.0, 30.0]}],
        formation={"lattice": {"shape": "square", "count": 9, "side_m": 5.0, "id_prefix": "U"}},
        obstacles={"balls": []},
    )
    p = control_params(parse_mission(d))
    off = p.offsets_m
    assert p.n == 9 and sorted(np.round(off[:, 0], 6)) == [-10.0] * 3 + [-5.0] * 3 + [0.0] * 3
    assert sorted(np.round(np.delete(off, p.leader, axis=0)[:, 1], 6))[:2] == [-5.0, -5.0]


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ({"lattice": {"count": 10, "side_m": 1.5}}, "formation.lattice.side_m: expected at least"),
        (
            {
                "lattice": {"count": 3, "side_m": 8.0},
                "slots": [{"vehicle": "F1", "offset_m": [-5, 0, 0]}],
            },
            "formation.slots: expected no slots",
        ),
        ({"lattice": {"count": 1, "side_m": 8.0}}, "formation.lattice.count"),
        ({"lattice": {"count": 5, "side_m": 8.0, "shape": "hex"}}, "formation.lattice.shape"),
    ],
)
def test_inconsistent_lattice_is_a_clear_mission_error(change: dict[str, Any], needle: str) -> None:
    d = mission_dict(vehicles=[{"id": "L", "start_m": [0.0, 0.0, 30.0]}], obstacles={"balls": []})
    d["formation"] = change
    with pytest.raises(MissionError) as err:
        parse_mission(d, source="m.yaml")
    assert needle in str(err.value)


def test_lattice_with_listed_followers_is_refused() -> None:
    d = mission_dict(obstacles={"balls": []})
    d["formation"] = {"lattice": {"count": 4, "side_m": 8.0}}
    with pytest.raises(MissionError, match="vehicles: expected only the leader"):
        parse_mission(d)


def test_lattice_start_inside_an_obstacle_names_the_generated_vehicle() -> None:
    d = mission_dict(vehicles=[{"id": "L", "start_m": [0.0, 0.0, 30.0]}])
    d["formation"] = {"lattice": {"count": 6, "side_m": 10.0}}
    d["obstacles"] = {"balls": [{"center_m": [-17.3, 0.0, 30.0], "radius_m": 2.0}]}
    with pytest.raises(MissionError, match=r"vehicles\[4\]\.start_m: expected a start outside"):
        parse_mission(d)


def test_range_graph_fields_are_checked() -> None:
    with pytest.raises(MissionError, match="radius_m"):
        make_mission(graph={"kind": "radius"})
    with pytest.raises(MissionError, match="k only goes with kind 'nearest'"):
        make_mission(graph={"kind": "complete", "k": 3})


def test_a_companion_listens_to_and_avoids_a_vehicle_that_is_not_its_neighbour() -> None:
    """Issue 11 item 5: with a sparse graph a follower's view held only its graph neighbours
    and the leader, so two vehicles that are not neighbours never repelled each other. It now
    listens to every vehicle within the listen radius (``near_vehicles``) and the core's
    avoidance acts between every present pair."""
    p = control_params(parse_mission(_lattice_dict()))
    q = p.offsets_m + np.array([0.0, 0.0, 30.0])  # every vehicle on its slot
    i = 10
    far = [j for j in range(p.n) if j != i and not p.adjacency[i, j]]
    j = max(far, key=lambda k: float(np.linalg.norm(q[k] - q[i])))  # a far non-neighbour
    q[j] = q[i] + np.array([1.6, 0.0, 0.0])  # has come close
    ids = [f"V{k}" for k in range(p.n)]
    radius = listen_radius_m(p)
    assert radius >= avoidance_reach_m(p) + 2.0 * p.v_max_m_s * LISTEN_UPDATE_S - 1e-9
    positions = {ids[k]: (float(x), float(y), float(z)) for k, (x, y, z) in enumerate(q)}
    near = near_vehicles(positions[ids[i]], positions, radius)
    assert ids[j] in near
    assert len(near) < p.n // 2, "far vehicles are not listened to"
    # a vehicle once listened to is let go only well beyond the radius
    out = q[i] + np.array([1.1 * radius, 0.0, 0.0])
    moved = {**positions, ids[j]: (float(out[0]), float(out[1]), float(out[2]))}
    assert ids[j] in near_vehicles(positions[ids[i]], moved, radius, near)
    assert ids[j] not in near_vehicles(positions[ids[i]], moved, radius)
    v = np.zeros_like(q)
    graph_only = p.adjacency[i].copy()
    graph_only[i] = True
    with_near = graph_only.copy()
    with_near[[ids.index(vid) for vid in near]] = True
    esc = EscapeState.initial(p.n)
    before = control_step(p, q, v, 0.0, esc, graph_only).f_formation[i]
    after = control_step(p, q, v, 0.0, esc, with_near).f_formation[i]
    away = (q[i] - q[j]) / np.linalg.norm(q[i] - q[j])
    assert abs(float(before @ away)) < 1e-6, "the graph alone does not see it"
    assert float(after @ away) > 10.0, "pushed away from it"


def test_no_avoidance_no_listening() -> None:
    p = control_params(parse_mission(_lattice_dict()))
    off = dataclasses.replace(p, k_v=0.0)
    assert avoidance_reach_m(off) == 0.0 and listen_radius_m(off) == 0.0
