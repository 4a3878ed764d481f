"""The leader's guide (``escape.guide``; EscapeParams.guide_*): the attraction pulls toward a
point a little way along the lone-vehicle shortest path to the target, not straight at it.

The rotating field gets a formation out of a trap once it is stuck in it; the guide keeps the
leader from flying into it (a cup opening toward it, a wall across the line: the straight pull
leads in and the way out is long). The path (companion.core.shortest, the graph stage only: it
is a direction to follow, not a length to report) is planned from the leader's position round
the balls grown by the vehicle radius, ``guide_clearance_m`` and the formation's half width
across its heading, at most ``guide_half_width_max_m`` (a leader that passes a wall as closely
as a lone vehicle would leaves its wing on the wall; a wide formation grown by all of it finds
every gap closed and goes round whole fields, while its followers can squeeze through), inside
the geofence (without one: above 2 m, not under the field), and planned again when the leader
is more than ``guide_replan_m`` off it or cannot see the point it is pulled to, at most once
per ``guide_replan_s``; while the pull point is hidden round a bend the leader is pulled to the
end of its leg instead. Within ``guide_lookahead_m`` of the target along the path the pull is
the target's own: arrival, GNRON and the repulsion are unchanged. Only the leader is guided;
the followers keep their slots (DESIGN.md section 3).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from companion.core.shortest import segment_blocked, shortest_path
from companion.core.types import ControlParams, FloatArray


def carrot(
    path: FloatArray, q: FloatArray, lookahead_m: float
) -> tuple[FloatArray, FloatArray, float]:
    """(the point ``lookahead_m`` along the polyline ``path`` (K, 3) beyond the point nearest
    ``q`` (3,) (its end if that is nearer), the end of the segment that nearest point is on,
    the distance from ``q`` to the polyline) [m]."""
    a, b = path[:-1], path[1:]
    d = b - a
    dd = np.maximum(np.einsum("kx,kx->k", d, d), 1e-12)
    t = np.clip(np.einsum("kx,kx->k", q - a, d) / dd, 0.0, 1.0)
    near = a + t[:, None] * d
    gap = np.sqrt(np.einsum("kx,kx->k", q - near, q - near))
    k = int(np.argmin(gap))
    seg = np.sqrt(dd)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = float(cum[k] + t[k] * seg[k]) + lookahead_m
    if s >= float(cum[-1]):
        return path[-1].copy(), b[k].copy(), float(gap[k])
    j = int(np.searchsorted(cum, s, side="right")) - 1
    point: FloatArray = a[j] + ((s - float(cum[j])) / float(seg[j])) * d[j]
    return point, b[k].copy(), float(gap[k])


def half_width_m(p: ControlParams) -> float:
    """How far the formation reaches across its heading [m]: the largest slot offset
    perpendicular to the (horizontal) heading psi."""
    h = np.array([np.cos(p.psi_rad), np.sin(p.psi_rad), 0.0])
    across = p.offsets_m - np.outer(p.offsets_m @ h, h)
    return float(np.sqrt(np.einsum("kx,kx->k", across, across)).max(initial=0.0))


def plan(p: ControlParams, q: FloatArray) -> FloatArray:
    """(K, 3) the guide from ``q`` to the target (the straight line when none is found)."""
    target = np.asarray(p.target_m, dtype=float)
    sp = shortest_path(
        q,
        target,
        p.centers_m,
        p.radii_m,
        inflate_m=p.vehicle_radius_m
        + p.escape.guide_clearance_m
        + min(half_width_m(p), p.escape.guide_half_width_max_m),
        refine=False,
        box_m=(np.array(p.escape.guide_box_min_m), np.array(p.escape.guide_box_max_m)),
    )
    if sp is None:
        return np.stack([q, target])
    return sp.points_m


# plans a guide from the leader's position; None: not yet (a planner off the control loop)
Planner = Callable[[ControlParams, FloatArray], FloatArray | None]


def guide_step(
    p: ControlParams,
    q: FloatArray,
    t_s: float,
    path: FloatArray,
    planned_s: float,
    planner: Planner | None = None,
) -> tuple[FloatArray, FloatArray, float]:
    """(the point the leader at ``q`` (3,) is pulled to, the guide, when it was planned [s]):
    ``path`` (K, 3) is kept unless the leader is off it or cannot see its pull point (see the
    module docstring); an empty ``path`` is planned at once. ``planner`` (default ``plan``,
    at once) may answer None, still planning: the old guide is followed meanwhile, without
    one the pull is the target's own."""
    ep = p.escape
    grown = p.radii_m + p.vehicle_radius_m
    point = corner = None
    if path.shape[0] >= 2:
        point, corner, off = carrot(path, q, ep.guide_lookahead_m)
        if not segment_blocked(q, point, p.centers_m, grown):
            if off <= ep.guide_replan_m or t_s - planned_s < ep.guide_replan_s:
                return point, path, planned_s
        elif t_s - planned_s < ep.guide_replan_s or not segment_blocked(
            q, corner, p.centers_m, grown
        ):
            # the pull point is round a corner: the corner (the end of this leg) instead
            return corner, path, planned_s
    new = plan(p, q) if planner is None else planner(p, q)
    if new is None:
        if point is None or corner is None:
            return np.asarray(p.target_m, dtype=float).copy(), path, planned_s
        visible = not segment_blocked(q, point, p.centers_m, grown)
        return (point if visible else corner), path, planned_s
    point, _, _ = carrot(new, q, ep.guide_lookahead_m)
    return point, new, t_s
