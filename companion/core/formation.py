"""Formation geometry: slot offsets (DESIGN.md section 3), heading, pair distances, graph."""

from __future__ import annotations

import math

import numpy as np

from companion.core.types import BoolArray, FloatArray
from companion.mission.schema import Mission, Slot


def slot_offset(slot: Slot) -> FloatArray:
    """(3,) offset of a slot from the leader in the formation frame [m].

    Formation frame: x forward (heading psi), y left, z up. The polar form is measured off the
    leader's REAR axis: o = -d [cos e cos b, cos e sin b, sin e] (b = bearing, e = elevation),
    so the paper's (d, theta) is (distance_m = d, bearing_deg = theta / 2).
    """
    if slot.offset_m is not None:
        return np.asarray(slot.offset_m, dtype=float)
    assert slot.distance_m is not None and slot.bearing_deg is not None
    d = slot.distance_m
    b = math.radians(slot.bearing_deg)
    e = math.radians(slot.elevation_deg)
    return np.array(
        [-d * math.cos(e) * math.cos(b), -d * math.cos(e) * math.sin(b), -d * math.sin(e)]
    )


def heading_rad(mission: Mission) -> float:
    """Formation heading psi, CCW from east [rad]: frozen along leader start -> target by default."""
    if mission.formation.heading == "fixed":
        assert mission.formation.heading_deg is not None
        return math.radians(mission.formation.heading_deg)
    start = mission.vehicles[mission.leader_index].start_m
    return math.atan2(mission.target_m[1] - start[1], mission.target_m[0] - start[0])


def rotation_z(psi_rad: float) -> FloatArray:
    """(3, 3) rotation formation frame -> ENU about z by psi."""
    c, s = math.cos(psi_rad), math.sin(psi_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def formation_offsets(mission: Mission) -> FloatArray:
    """(N, 3) slot offsets in the formation frame [m], leader row 0, mission vehicle order."""
    ids = mission.vehicle_ids
    out = np.zeros((len(ids), 3))
    for slot in mission.formation.slots:
        out[ids.index(slot.vehicle)] = slot_offset(slot)
    return out


def adjacency(mission: Mission) -> BoolArray:
    """(N, N) symmetric bool adjacency of the communication graph, False on the diagonal.

    Range-limited kinds are fixed by the formation geometry (not by where the vehicles are, so
    the graph and the potential of eq. 18 do not jump in flight): ``radius`` joins two vehicles
    whose slots are at most ``radius_m`` apart, ``nearest`` each vehicle to its ``k`` nearest
    slots (ties by mission order; the relation is made symmetric); both add the leader's edges
    (every follower's slot is placed from the leader's state).
    """
    ids = mission.vehicle_ids
    n = len(ids)
    lead = mission.leader_index
    adj = np.zeros((n, n), dtype=bool)
    kind = mission.graph.kind
    if kind == "complete":
        adj[:] = True
    elif kind == "leader_star":
        adj[lead, :] = True
        adj[:, lead] = True
    elif kind in ("radius", "nearest"):
        d = pair_distances(formation_offsets(mission))
        if kind == "radius":
            assert mission.graph.radius_m is not None
            adj = d <= mission.graph.radius_m + 1e-9
        else:
            assert mission.graph.k is not None
            k = min(mission.graph.k, n - 1)
            np.fill_diagonal(d, np.inf)
            near = np.argsort(d, axis=1, kind="stable")[:, :k]
            adj[np.repeat(np.arange(n), k), near.ravel()] = True
            adj |= adj.T
        adj[lead, :] = True
        adj[:, lead] = True
    else:
        for a, b in mission.graph.edges:
            i, j = ids.index(a), ids.index(b)
            adj[i, j] = adj[j, i] = True
    np.fill_diagonal(adj, False)
    return adj


def pair_distances(offsets: FloatArray) -> FloatArray:
    """(N, N) desired distances d_ij = ||o_i - o_j|| [m] (same in any frame)."""
    diff = offsets[:, None, :] - offsets[None, :, :]
    out: FloatArray = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
    return out


def slots(leader_pos_m: FloatArray, offsets_enu_m: FloatArray) -> FloatArray:
    """(N, 3) slot positions s_i = q_L + R(psi) o_i [m] (offsets already rotated to ENU)."""
    return leader_pos_m[None, :] + offsets_enu_m
