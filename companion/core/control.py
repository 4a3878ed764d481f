"""The control law (eq. 17) for a whole swarm or one companion's partial view, and "arrived".

``control_step`` is pure: positions/velocities/time/escape state in, command and forces out.
The ideal simulator calls it with every vehicle present; a companion calls it with only itself
and the neighbours it has heard from marked present (absent rows may hold anything, even NaN).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from companion.core.arrival import arrival, goal_blocked, held_off
from companion.core.escape import update_escape
from companion.core.forces import (
    attraction,
    attraction_potential,
    avoidance,
    formation,
    limit_velocity,
    mission_repulsion,
    saturate,
)
from companion.core.guide import Planner, guide_step
from companion.core.types import (
    BoolArray,
    ControlOutput,
    ControlParams,
    EscapeState,
    FloatArray,
    IntArray,
)


def _present(p: ControlParams, present: BoolArray | None) -> BoolArray:
    if present is None:
        return p.all_present
    return np.asarray(present, dtype=bool)


_repulse = mission_repulsion  # the mission's balls with its gains


def _avoid(
    p: ControlParams,
    q: FloatArray,
    present: BoolArray | None,
    with_potential: bool = False,
    v: FloatArray | None = None,
    deaf: BoolArray | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``avoidance`` between every pair with the mission's gains (zeros and inf when no
    pair has a range: complete graph, or k_v = 0)."""
    if p.avoid_scan_m <= 0.0 or p.k_v <= 0.0:
        n = q.shape[0]
        return np.zeros((n, 3)), np.zeros(n), np.full(n, np.inf)
    return avoidance(
        q,
        p.avoid_range_m,
        k_v=p.k_v,
        scan_m=p.avoid_scan_m,
        vehicle_radius=p.vehicle_radius_m,
        rho_min=p.rho_min_m,
        present=present,
        with_potential=with_potential,
        v=v,
        brake_m_s2=p.a_max_m_s2,
        deaf=deaf,
    )


def goals(p: ControlParams, q: FloatArray, present: BoolArray | None = None) -> FloatArray:
    """(N, 3) goals [m]: the target for the leader, s_i = q_L + R(psi) o_i for followers.

    Without the leader present a follower's goal is its own position (no attraction).
    """
    pres = _present(p, present)
    if pres[p.leader]:
        g = q[p.leader][None, :] + p.offsets_m
    else:
        g = np.array(q, dtype=float, copy=True)
    g[p.leader] = p.target_m
    out: FloatArray = g
    return out


def formation_fade(p: ControlParams, q: FloatArray, present: BoolArray) -> float:
    """How much of the formation force acts in full: 1 far out, fading linearly from d* to 0
    at the goal radius as the leader comes to the target, so that every vehicle then holds its own goal (a
    follower held off an obstructed slot would otherwise pull the leader off the target, or
    push a neighbour off a free slot). What fades is the pull and the spacing push of pairs
    farther apart than ``keep_push_m``; the push inside it (``formation``'s F_k) and the
    avoidance between every pair are never weakened."""
    if not present[p.leader]:
        return 1.0
    to_t = q[p.leader] - p.target_m
    span = max(p.d_star_m - p.goal_radius_m, 1e-9)
    return min(1.0, max(0.0, (float(np.sqrt(to_t @ to_t)) - p.goal_radius_m) / span))


def pair_fade(
    p: ControlParams, q: FloatArray, goal: FloatArray, present: BoolArray
) -> tuple[float | FloatArray, FloatArray, BoolArray | None, BoolArray]:
    """``formation``'s fade and short-range distances, ``avoidance``'s ``deaf`` pairs, and the
    rows whose repulsion carries the GNRON factor: the leader, and within d* of the target
    every follower whose slot may (``goal_factor``: its slot is then an equilibrium, as the
    target is the leader's; far out a follower on its moving slot keeps its full avoidance).

    ``formation_fade`` for every pair, ``keep_push_m``, and every vehicle feeling every other;
    except within d* of the target (fade < 1, the slots standing still) for a follower whose
    slot is obstructed (``goal_blocked``). It can never stand at its slot, so its formation
    force is gone altogether (fade 0, no short-range push), and the leader, which must stand
    at the target, has the right of way over it: the follower still avoids the leader, the
    leader no longer the follower. Otherwise the follower, held beside the target by the ball
    that obstructs its slot, holds the leader off the target where its push balances the
    attraction (seen: the leader kept 3.3 m from the target for good by the formation push,
    1.8 m by the short-range push alone, 1.2 m by the avoidance alone), and itself off its
    reachable point, where the arrival rule looks for it."""
    fade = formation_fade(p, q, present)
    if fade >= 1.0 or p.m == 0:
        return fade, p.keep_push_m, None, p.is_leader
    rows = np.flatnonzero(present & ~p.is_leader)
    hit, may = goal_blocked(p, goal, rows)
    factor = p.is_leader.copy()
    factor[rows[may]] = True
    blocked = rows[hit]
    if blocked.size == 0:
        return fade, p.keep_push_m, None, factor
    pairs = np.full((p.n, p.n), fade)
    keep = np.array(p.keep_push_m, copy=True)
    for arr in (pairs, keep):
        arr[blocked, :] = 0.0
        arr[:, blocked] = 0.0
    deaf = np.zeros((p.n, p.n), dtype=bool)
    deaf[p.leader, blocked] = True
    return pairs, keep, deaf, factor


def _held(
    p: ControlParams, q: FloatArray, goal: FloatArray, present: BoolArray
) -> Callable[[IntArray], BoolArray] | None:
    """``held_off`` on these positions and goals for the escape to ask, once the leader is
    within d* of the target: the slots then stand still (far out they move with the leader,
    and a follower pinned beside one must still be free to escape so the formation passes)."""
    if not present[p.leader]:
        return None
    to_t = q[p.leader] - p.target_m
    if float(to_t @ to_t) > p.d_star_m**2:
        return None
    return lambda rows: held_off(p, q, goal, rows)


def control_step(
    p: ControlParams,
    q: FloatArray,
    v: FloatArray,
    t_s: float,
    escape: EscapeState,
    present: BoolArray | None = None,
    planner: Planner | None = None,
) -> ControlOutput:
    """Evaluate eq. 17 at time ``t_s`` for every present vehicle; ``planner`` plans the
    leader's guide (default at once, companion.core.guide.plan).

    q, v: (N, 3) ENU positions [m] and velocities [m/s]; present: (N,) bool (default all).
    u = sat(F_a + sum F_r + sum F_ij + F_e - k_d (v_i - v_L), a_max) for followers,
    with -k_d v_L for the leader.
    """
    pres = _present(p, present)
    all_in = present is None or bool(pres.all())
    if not all_in:
        q = np.where(pres[:, None], q, 0.0)
        v = np.where(pres[:, None], v, 0.0)
    goal = goals(p, q, pres)
    guide = None
    if p.escape.enabled and p.escape.guide and pres[p.leader]:
        guide = guide_step(p, q[p.leader], t_s, escape.guide_m, escape.guide_planned_s, planner)
        pull = goal.copy()
        pull[p.leader] = guide[0]
        f_a = attraction(q, pull, p.k_t, p.d_star_m)
    else:
        f_a = attraction(q, goal, p.k_t, p.d_star_m)
    fade, keep, deaf, factor = pair_fade(p, q, goal, pres)
    f_r, _, clearance = _repulse(
        p,
        q,
        goal=goal,
        with_potential=False,
        gnron_rows=factor,
    )
    edges = p.adjacency if all_in else p.adjacency & pres[:, None] & pres[None, :]
    f_f, _, neighbour = formation(
        q,
        edges,
        p.d_des_m,
        p.k_a,
        with_potential=False,
        fade=fade,
        keep_m=keep,
    )
    f_v, _, close = _avoid(p, q, None if all_in else pres, v=v, deaf=deaf)
    f_f = f_f + f_v
    neighbour = np.minimum(neighbour, close)
    v_ref = v[p.leader] if pres[p.leader] else np.zeros(3)
    f_d = -p.k_d * (v - v_ref[None, :])
    f_d[p.leader] = -p.k_d * v[p.leader]
    f_cons = f_a + f_r + f_f
    esc, f_e = update_escape(
        p.escape,
        escape,
        t_s=t_s,
        v=v,
        to_goal=goal - q,
        f_repulse=f_r,
        f_conservative=f_cons,
        trigger_min_m=p.trigger_min_m,
        leader=p.leader,
        present=pres,
        preferred=p.preferred_m,
        f_formation=f_f,
        q=q,
        held=_held(p, q, goal, pres),
    )
    if guide is not None:  # (update_escape's state starts without a guide)
        esc = dataclasses.replace(esc, guide_m=guide[1], guide_planned_s=guide[2])
    u = saturate(f_cons + f_e + f_d, p.a_max_m_s2)
    if not all_in:
        absent = ~pres
        for arr in (u, f_a, f_r, f_f, f_e, f_d):
            arr[absent] = 0.0
        clearance = np.where(pres, clearance, np.inf)
        neighbour = np.where(pres, neighbour, np.inf)
    return ControlOutput(
        u=u,
        f_attract=f_a,
        f_repulse=f_r,
        f_formation=f_f,
        f_escape=f_e,
        f_damping=f_d,
        goal_m=goal,
        clearance_m=clearance,
        neighbour_m=neighbour,
        escape=esc,
    )


def advance(
    p: ControlParams, q: FloatArray, v: FloatArray, u: FloatArray, dt_s: float
) -> tuple[FloatArray, FloatArray]:
    """One semi-implicit (symplectic) Euler step of q'' = u with the velocity limits.

    v' = limit(v + u dt) (whole vector scaled: |v| <= v_max, climb, descent); q' = q + v' dt.
    """
    v_new = limit_velocity(v + u * dt_s, p.v_max_m_s, p.climb_m_s, p.descent_m_s)
    return q + v_new * dt_s, v_new


def energy(
    p: ControlParams,
    q: FloatArray,
    v: FloatArray,
    goal: FloatArray | None = None,
    present: BoolArray | None = None,
) -> float:
    """Eq. 18: sum_i [U_a + sum_o U_r + 1/2 sum_j U_ij + 1/2 |v_i|^2] [m^2/s^2].

    U_ij is shifted to k_a (r + d^2/r - 2d) so a perfect formation has zero formation energy.
    ``goal`` defaults to ``goals(p, q)``; pass fixed goals to evaluate frozen-slot systems.
    """
    pres = _present(p, present)
    g = goals(p, q, pres) if goal is None else goal
    qs, gs, vs = q[pres], g[pres], v[pres]
    u_a = attraction_potential(qs, gs, p.k_t, p.d_star_m)
    _, u_r, _ = _repulse(
        p,
        qs,
        goal=gs,
        gnron_rows=p.is_leader[pres],
    )
    edges = p.adjacency[np.ix_(pres, pres)]
    _, u_f, _ = formation(qs, edges, p.d_des_m[np.ix_(pres, pres)], p.k_a)
    _, u_v, _ = _avoid(p, q, pres, with_potential=True)
    kin = 0.5 * np.einsum("ik,ik->i", vs, vs)
    return float(np.sum(u_a + u_r + 0.5 * u_f + kin) + 0.5 * np.sum(u_v[pres]))


def slot_status(
    p: ControlParams, q: FloatArray, v: FloatArray, present: BoolArray | None = None
) -> tuple[BoolArray, BoolArray]:
    """(in_slot, obstructed), both (N,) bool, for the present followers (leader row False):
    the follower half of ``companion.core.arrival.arrival`` (the one rule; see there)."""
    a = arrival(p, q, v, present)
    follower = ~p.leader_mask
    return a.in_place & follower, a.obstructed & follower


def leader_arrived(
    p: ControlParams,
    q: FloatArray,
    v: FloatArray,
    present: BoolArray | None = None,
    *,
    displaced: bool = False,
) -> bool:
    """The leader half of ``arrival``: present, slow, within the goal radius of the target (or,
    when the target itself is obstructed, at its nearest reachable point). ``displaced`` is
    accepted for old callers and ignored: the leader no longer gives way to its followers near
    the target (its formation force fades out within d*), so it must be at the target."""
    del displaced
    return bool(arrival(p, q, v, present).in_place[p.leader])


def arrived(
    p: ControlParams, q: FloatArray, v: FloatArray, present: BoolArray | None = None
) -> bool:
    """The one success test: ``arrival(p, q, v, present).arrived``."""
    return arrival(p, q, v, present).arrived


def tracking_errors(p: ControlParams, q: FloatArray) -> FloatArray:
    """(N,) ||q_i - s_i|| [m] for followers; NaN for the leader."""
    s = q[p.leader][None, :] + p.offsets_m
    e = np.linalg.norm(q - s, axis=1)
    e[p.leader] = np.nan
    out: FloatArray = e
    return out


def energy_series(p: ControlParams, q: FloatArray, v: FloatArray) -> FloatArray:
    """(T,) eq. 18 along a sampled run: q, v (T, N, 3), every vehicle present, slots moving
    with the leader (same value as ``energy`` at each sample, computed in one pass)."""
    t, n, _ = q.shape
    g = q[:, p.leader, None, :] + p.offsets_m[None, :, :]
    g[:, p.leader] = p.target_m
    flat_q = q.reshape(-1, 3)
    flat_g = g.reshape(-1, 3)
    u_a = attraction_potential(flat_q, flat_g, p.k_t, p.d_star_m).reshape(t, n)
    _, u_r, _ = _repulse(
        p,
        flat_q,
        goal=flat_g,
        gnron_rows=np.tile(p.is_leader, t),
    )
    out = (u_a + u_r.reshape(t, n)).sum(axis=1) + 0.5 * np.einsum("tik,tik->t", v, v)
    chunk = max(1, 2_000_000 // max(1, n * n * 3))
    d = p.d_des_m
    for a in range(0, t, chunk):
        qs = q[a : a + chunk]
        diff = qs[:, :, None, :] - qs[:, None, :, :]
        r = np.maximum(np.sqrt(np.einsum("tijk,tijk->tij", diff, diff)), 1e-3)
        u_f = np.where(p.adjacency, p.k_a * (r + d * d / r - 2.0 * d), 0.0)
        out[a : a + chunk] += 0.5 * u_f.sum(axis=(1, 2))
    for k in range(t if p.avoid_scan_m > 0.0 and p.k_v > 0.0 else 0):
        _, u_v, _ = _avoid(p, q[k], None, with_potential=True)
        out[k] += 0.5 * float(u_v.sum())
    result: FloatArray = out
    return result


def tracking_error_series(p: ControlParams, q: FloatArray) -> FloatArray:
    """(T, N) ||q_i - s_i|| [m] along a sampled run (NaN for the leader)."""
    s = q[:, p.leader, None, :] + p.offsets_m[None, :, :]
    e = np.sqrt(np.einsum("tik,tik->ti", q - s, q - s))
    e[:, p.leader] = np.nan
    out: FloatArray = e
    return out
