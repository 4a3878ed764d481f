"""Compile a validated Mission into the arrays and numbers the control law uses."""

from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np

from companion.core.formation import (
    adjacency,
    formation_offsets,
    heading_rad,
    pair_distances,
    rotation_z,
)
from companion.core.grid import build_grid
from companion.core.types import ControlParams, EscapeParams, FloatArray
from companion.mission.schema import Mission

GUIDE_FLOOR_M = 2.0  # without a geofence the guide stays this high (ENU z) [m]


def _frozen(a: FloatArray) -> FloatArray:
    a = np.ascontiguousarray(a, dtype=float)
    a.setflags(write=False)
    return a


def control_params(
    mission: Mission, *, escape: Literal["none", "rotating"] | None = None
) -> ControlParams:
    """ControlParams for ``mission``; ``escape`` overrides ``mission.escape.method``."""
    g, lim, esc, tol_ = mission.gains, mission.limits, mission.escape, mission.tolerances
    method = escape if escape is not None else esc.method
    psi = heading_rad(mission)
    rot = rotation_z(psi)
    off = formation_offsets(mission)
    balls = mission.balls
    centers = np.array([b.center_m for b in balls], dtype=float).reshape(-1, 3)
    radii = np.array([b.radius_m for b in balls], dtype=float).reshape(-1)
    # balls in cell-index order: the repulsion only looks at neighbouring cells
    grid = None
    if len(balls):
        grid, order = build_grid(centers, float(radii.max()) + lim.vehicle_radius_m + g.p_o_m)
        centers, radii = centers[order], radii[order]
    adj = adjacency(mission)
    adj.setflags(write=False)
    n = len(mission.vehicles)
    d_des = pair_distances(off)
    avoid = np.minimum(g.p_v_m, np.maximum(d_des - 2.0 * lim.vehicle_radius_m, 0.0))
    np.fill_diagonal(avoid, 0.0)
    tol = np.full(n, max(tol_.slot_tolerance_m, esc.follower_min_error_m))
    # within d* of the target the leader holds it by attraction alone (the formation's pull has
    # faded, GNRON keeps the target an equilibrium): an escape there only sends it off on a loop
    tol[mission.leader_index] = max(tol_.goal_radius_m, g.d_star_m)
    box_lo: tuple[float, float, float] = (-np.inf, -np.inf, GUIDE_FLOOR_M)
    box_hi: tuple[float, float, float] = (np.inf, np.inf, np.inf)
    if lim.geofence is not None:
        lo, hi = lim.geofence.min_m, lim.geofence.max_m
        box_lo, box_hi = (lo[0], lo[1], lo[2]), (hi[0], hi[1], hi[2])
    everyone = np.ones(n, dtype=bool)
    everyone.setflags(write=False)
    lead_mask = np.zeros(n, dtype=bool)
    lead_mask[mission.leader_index] = True
    lead_mask.setflags(write=False)
    return ControlParams(
        n=n,
        leader=mission.leader_index,
        target_m=_frozen(np.asarray(mission.target_m, dtype=float)),
        psi_rad=psi,
        offsets_m=_frozen(off @ rot.T),
        adjacency=adj,
        d_des_m=_frozen(d_des),
        d_des_max_m=float(d_des.max()),
        k_v=g.k_v,
        avoid_range_m=_frozen(avoid),
        keep_push_m=_frozen(np.where(avoid > 0.0, avoid + 2.0 * lim.vehicle_radius_m, 0.0)),
        avoid_scan_m=(2.0 * lim.vehicle_radius_m + float(avoid.max())) if avoid.any() else 0.0,
        centers_m=_frozen(centers),
        radii_m=_frozen(radii),
        obstacle_grid=grid,
        preferred_m=_frozen(rot @ np.array([0.0, 1.0, 0.0])),
        k_a=g.k_a,
        k_t=g.k_t,
        k_r=g.k_r,
        k_d=g.k_d,
        p_o_m=g.p_o_m,
        d_star_m=g.d_star_m,
        rho_min_m=g.rho_min_m,
        vehicle_radius_m=lim.vehicle_radius_m,
        gnron_n=g.gnron.n if g.gnron is not None else 0.0,
        gnron_s0_m=g.gnron.s0_m if g.gnron is not None else 1.0,
        v_max_m_s=lim.v_max_m_s,
        a_max_m_s2=lim.a_max_m_s2,
        climb_m_s=lim.climb_m_s,
        descent_m_s=lim.descent_m_s,
        min_separation_m=lim.min_separation_m,
        goal_radius_m=tol_.goal_radius_m,
        goal_speed_m_s=tol_.goal_speed_m_s,
        slot_tolerance_m=tol_.slot_tolerance_m,
        settled_force_m_s2=tol_.settled_force_m_s2,
        escape=EscapeParams(
            enabled=method == "rotating",
            k_e=g.k_e,
            magnitude_ratio=esc.magnitude_ratio,
            magnitude_cap=esc.magnitude_cap_m_s2,
            eta=g.eta,
            stall_speed=esc.stall_speed_m_s,
            confirm_s=esc.confirm_s,
            progress_window_s=esc.progress_window_s,
            progress_min_m=esc.progress_min_m,
            oppose_cos=esc.oppose_cos,
            release_cos=esc.release_cos,
            timeout_s=esc.timeout_s,
            cooldown_s=esc.cooldown_s,
            max_activations=esc.max_activations,
            stuck_follower_min_m=tol_.slot_tolerance_m,
            goal_radius_m=tol_.goal_radius_m,
            goal_speed_m_s=tol_.goal_speed_m_s,
            relax_beyond_m=g.d_star_m,
            memory_radius_m=esc.memory_radius_m,
            max_repeats=esc.max_repeats,
            guide=esc.guide.enabled,
            guide_clearance_m=esc.guide.clearance_m,
            guide_lookahead_m=esc.guide.lookahead_m,
            guide_replan_m=esc.guide.replan_m,
            guide_replan_s=esc.guide.replan_s,
            guide_half_width_max_m=(
                np.inf if esc.guide.half_width_max_m is None else esc.guide.half_width_max_m
            ),
            guide_box_min_m=box_lo,
            guide_box_max_m=box_hi,
        ),
        trigger_min_m=_frozen(tol),
        all_present=everyone,
        leader_mask=lead_mask,
    )


def with_extra_balls(p: ControlParams, centers_m: FloatArray, radii_m: FloatArray) -> ControlParams:
    """``p`` with more ball obstacles (e.g. a vehicle that went silent, at its last known
    position), the cell index rebuilt over all of them."""
    centers_m = np.asarray(centers_m, dtype=float).reshape(-1, 3)
    radii_m = np.asarray(radii_m, dtype=float).reshape(-1)
    if radii_m.size == 0:
        return p
    centers = np.concatenate([p.centers_m, centers_m])
    radii = np.concatenate([p.radii_m, radii_m])
    grid, order = build_grid(centers, float(radii.max()) + p.vehicle_radius_m + p.p_o_m)
    return dataclasses.replace(
        p,
        centers_m=_frozen(centers[order]),
        radii_m=_frozen(radii[order]),
        obstacle_grid=grid,
    )
