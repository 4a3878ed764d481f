"""Whom a companion listens to beyond its graph neighbours: every vehicle it may have to avoid.

The avoidance between vehicles acts between every pair, whatever the formation graph
(``companion.core.forces.avoidance``), so a companion needs the states of the vehicles near it,
not only of its graph neighbours. Taking every vehicle's state would make the cost per
companion grow with the swarm; instead it takes the states of the vehicles within
``listen_radius_m``, judged on where each is known to be (its state while it is listened to,
else the position its retained status carries, ``update_s`` old at most), so the cost stays
flat as the swarm grows at a given density (pure, no I/O).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

from companion.core.types import ControlParams

Vec3 = tuple[float, float, float]

#: how old the position a vehicle is judged on can be, plus the time to start listening [s]:
#: statuses (which carry it) go out once a second, looked at every 0.25 s (swarm/bus.py)
LISTEN_UPDATE_S = 1.5
#: a vehicle is let go only beyond this times the listen radius (no flapping on its edge)
KEEP_FACTOR = 1.25


def avoidance_reach_m(p: ControlParams) -> float:
    """The largest distance at which two vehicles still feel each other's avoidance: its
    scan range plus the braking distance of two vehicles closing at 2 v_max (``avoidance``
    moves the barrier out by it); 0 without avoidance."""
    if p.avoid_scan_m <= 0.0 or p.k_v <= 0.0:
        return 0.0
    return p.avoid_scan_m + (2.0 * p.v_max_m_s) ** 2 / (4.0 * p.a_max_m_s2)


def listen_radius_m(p: ControlParams, update_s: float = LISTEN_UPDATE_S) -> float:
    """How near a vehicle must be to be listened to: one that is farther cannot come within
    the avoidance reach in ``update_s`` (how old the position it is judged on can be, plus the
    time to start listening), both flying at v_max toward each other; 0 without avoidance."""
    reach = avoidance_reach_m(p)
    return 0.0 if reach <= 0.0 else reach + 2.0 * p.v_max_m_s * update_s


def near_vehicles(
    own_m: Vec3,
    positions: Mapping[str, Vec3],
    radius_m: float,
    listening: Iterable[str] = (),
) -> set[str]:
    """The vehicles of ``positions`` (id -> last known position) to listen to: those within
    ``radius_m`` of ``own_m``, and those already ``listening`` within ``KEEP_FACTOR`` times
    it. A vehicle with no known position is not listened to (its status will say where)."""
    keep = set(listening)
    out = set()
    for vid, pos in positions.items():
        d = math.dist(own_m, pos)
        if d <= radius_m or (vid in keep and d <= KEEP_FACTOR * radius_m):
            out.add(vid)
    return out
