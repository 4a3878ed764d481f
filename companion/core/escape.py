"""The 3-D rotating field (eq. 14-16, made well defined) and its stall / no-progress detector.

Per vehicle, with N_hat the unit resultant repulsion and g_hat the unit goal direction:
- trigger: an obstacle within P_o, not at the goal, goal opposed by the repulsion
  (N_hat . g_hat <= -oppose_cos), and stalled (|F| <= eta and |v| <= stall speed) or no
  progress toward the goal over the last window; it must hold for ``confirm_s``; not during
  the cool-down, at most ``max_activations`` times, and at most ``max_repeats`` times within
  ``memory_radius_m`` of one place (remembered escapes: the field does not circle one cluster
  for ever); never for a vehicle already at the nearest point an obstructed goal allows;
- on activation the rotation axis k = N_hat x t0 is latched, t0 = g_hat projected on the plane
  perpendicular to N_hat (else the velocity's projection, else the formation's left, else up);
  a follower turns about the leader's axis when the leader has one;
- while active F_e = min(k_e + ratio |F_r| + b, cap) * t_hat, t_hat = unit(k x N_hat):
  perpendicular to the repulsion, circling the obstacle one way; b = max(0, -(F_a + F_f).t_hat)
  cancels the part of the other forces that pulls back along the tangent (in a concave trap
  the way out first leads away from the goal);
- a vehicle that had an axis keeps it when the goal is again nearly straight behind the
  obstacle (|t0| < 0.3): it goes on turning the same way (no dithering in concave traps);
- once the leader has arrived (within the goal radius and slower than goal speed) no
  follower field triggers and an active one is released: there is nowhere better to go
  (followers escaping then push the leader off the target and the formation off its place);
- release: no obstacle in range, back within the trigger distance of the goal, or the goal
  no longer opposed (N_hat . g_hat > -release_cos)
  AND closer to the goal than at activation (so a concave trap is left, not just its rim),
  or the timeout; then the cool-down starts.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from companion.core.types import BoolArray, EscapeParams, EscapeState, FloatArray, IntArray

_EPS = 1e-9
_REUSE_BELOW = 0.3  # |goal projection| under which a previous axis is kept


def _norm(x: FloatArray) -> FloatArray:
    out: FloatArray = np.sqrt(np.einsum("...k,...k->...", x, x))
    return out


def _unit(x: FloatArray) -> tuple[FloatArray, FloatArray]:
    n = _norm(x)
    return x / np.maximum(n, _EPS)[..., None], n


def _project_off(x: FloatArray, n_hat: FloatArray) -> FloatArray:
    """Component of each row of x perpendicular to the unit row of n_hat."""
    out: FloatArray = x - np.einsum("ik,ik->i", x, n_hat)[:, None] * n_hat
    return out


def latch_axis(
    n_hat: FloatArray, g_hat: FloatArray, v: FloatArray, preferred: FloatArray
) -> FloatArray:
    """(K, 3) unit rotation axes k = N_hat x t0 for K vehicles (see module docstring)."""
    t0 = _project_off(g_hat, n_hat)
    for fallback in (
        v,
        np.broadcast_to(preferred, v.shape),
        np.broadcast_to([0.0, 0.0, 1.0], v.shape),
    ):
        weak = _norm(t0) < 1e-3
        if not weak.any():
            break
        alt = _project_off(np.asarray(fallback, dtype=float), n_hat)
        t0 = np.where(weak[:, None], alt, t0)
    axis, _ = _unit(_cross(n_hat, t0))
    return axis


def _cross(a: FloatArray, b: FloatArray) -> FloatArray:
    """Row-wise cross product of (K, 3) arrays (b may broadcast)."""
    out: FloatArray = a[..., _I1] * b[..., _I2] - a[..., _I2] * b[..., _I1]
    return out


_I1 = np.array([1, 2, 0])
_I2 = np.array([2, 0, 1])


def _pulled_leader(
    ep: EscapeParams,
    state: EscapeState,
    f_repulse: FloatArray,
    f_formation: FloatArray,
    to_goal: FloatArray,
    dg: FloatArray,
    leader: int,
    present: BoolArray,
) -> FloatArray:
    """``f_repulse`` with the leader's row replaced by its followers' pull when that pull is
    what holds it: no obstacle in range, no progress, the pull against the goal. The leader's
    field then turns about it like about an obstacle (the formation is led round what pins its
    followers)."""
    if not present[leader] or dg[leader] <= ep.relax_beyond_m:
        return f_repulse
    if float(f_repulse[leader] @ f_repulse[leader]) > 0.0:
        return f_repulse
    if not (state.no_progress[leader] or state.active[leader]):
        return f_repulse
    pull = f_formation[leader]
    pn = float(np.sqrt(pull @ pull))
    if pn <= ep.eta or float(pull @ to_goal[leader]) > -ep.release_cos * pn * float(dg[leader]):
        return f_repulse
    out = f_repulse.copy()
    out[leader] = pull
    return out


def update_escape(
    ep: EscapeParams,
    state: EscapeState,
    *,
    t_s: float,
    v: FloatArray,
    to_goal: FloatArray,
    f_repulse: FloatArray,
    f_conservative: FloatArray,
    trigger_min_m: FloatArray,
    leader: int,
    present: BoolArray,
    preferred: FloatArray,
    f_formation: FloatArray | None = None,
    q: FloatArray | None = None,
    held: Callable[[IntArray], BoolArray] | None = None,
) -> tuple[EscapeState, FloatArray]:
    """Advance the detector to time ``t_s`` and return (new state, F_e (N, 3) [m/s^2]).

    to_goal (N, 3) = goal - q [m]; f_conservative = F_a + F_r + F_f; trigger_min_m (N,) is the
    distance to the goal under which no trigger fires (leader: the larger of goal radius and
    d*; followers: the larger of slot tolerance and escape.follower_min_error_m).
    ``q`` (N, 3) positions [m]: where activations start is remembered, and no vehicle starts
    one within ``memory_radius_m`` of ``max_repeats`` of its earlier ones (the field does not
    circle one cluster for ever). ``held(rows)`` -> (K,) bool: which of the vehicles about to
    start an activation are already as near their goal as an obstacle lets them be (its goal
    is obstructed): those do not start (circling cannot bring them nearer) and wait
    ``confirm_s`` before they are asked again (asked only then: it costs a bisection).
    """
    dg = np.sqrt(np.einsum("ik,ik->i", to_goal, to_goal))
    if f_formation is not None:
        f_repulse = _pulled_leader(ep, state, f_repulse, f_formation, to_goal, dg, leader, present)
    fr_n = np.sqrt(np.einsum("ik,ik->i", f_repulse, f_repulse))
    near = present & (fr_n > 1e-9)
    any_near = bool(near.any())
    # the leader has arrived (at the target and slow): there is no better place for a follower
    # to escape to, so no follower field (re)triggers and an active one is released
    lead_done = (
        bool(present[leader])
        and float(dg[leader]) <= ep.goal_radius_m
        and float(v[leader] @ v[leader]) <= ep.goal_speed_m_s**2
    )

    # no-progress windows (kept running everywhere, cheap)
    win_ref = state.window_ref_m
    win_start = state.window_start_s
    no_progress = state.no_progress
    if t_s - float(win_start.min()) >= ep.progress_window_s or np.isnan(win_ref.min()):
        done = present & (t_s - win_start >= ep.progress_window_s)
        first = np.isnan(win_ref)
        ref = np.where(first, dg, win_ref)
        no_progress = np.where(done, (ref - dg) < ep.progress_min_m, no_progress)
        win_ref = np.where(done | (first & present), dg, win_ref)
        win_start = np.where(done, t_s, win_start)

    # a stuck formation (the leader makes no progress farther than d* from the target) lets
    # the followers that hold it back escape as soon as they are off their slots: with the
    # leader itself near an obstacle every follower (the formation may be held by one blocked
    # follower in a narrow gap); with the leader in the clear, held only by its followers' pull,
    # those pinned against a ball ahead (repulsion against the formation's way, whose own
    # field never fires under follower_min_error_m). Not near the target (an obstructed slot
    # displaces the equilibrium) and not the followers with balls beside them: letting those
    # escape tangles them among the balls
    if bool(no_progress[leader]) and dg[leader] > max(trigger_min_m[leader], ep.relax_beyond_m):
        if bool(near[leader]):
            relax = np.ones(len(dg), dtype=bool)
        else:
            way = to_goal[leader] / max(float(dg[leader]), _EPS)
            relax = near & (f_repulse @ way <= -ep.oppose_cos * fr_n)
        relax[leader] = False
        trigger_min_m = np.where(relax, ep.stuck_follower_min_m, trigger_min_m)

    any_active = bool(state.active.any())
    maybe = np.zeros(0, dtype=bool)
    if any_near:
        # cheap conditions first: only slow or stuck vehicles near an obstacle can trigger
        fc = np.einsum("ik,ik->i", f_conservative, f_conservative)
        vv = np.einsum("ik,ik->i", v, v)
        stalled = (fc <= ep.eta * ep.eta) & (vv <= ep.stall_speed * ep.stall_speed)
        maybe = near & (dg > trigger_min_m) & (stalled | no_progress)
        if lead_done:
            maybe[np.arange(len(maybe)) != leader] = False
    if not any_active and not (any_near and maybe.any()):
        if not np.isnan(state.candidate_since_s).all():
            cand_since = np.where(present, np.nan, state.candidate_since_s)
        else:
            cand_since = state.candidate_since_s
        new = EscapeState(
            active=state.active,
            axis=state.axis,
            since_s=state.since_s,
            start_dist_m=state.start_dist_m,
            cooldown_until_s=state.cooldown_until_s,
            activations=state.activations,
            candidate_since_s=cand_since,
            window_start_s=win_start,
            window_ref_m=win_ref,
            no_progress=no_progress,
            starts_m=state.starts_m,
        )
        return new, np.zeros_like(f_repulse)

    n_hat = f_repulse / np.maximum(fr_n, _EPS)[:, None]
    g_hat = to_goal / np.maximum(dg, _EPS)[:, None]
    cosg = np.einsum("ik,ik->i", n_hat, g_hat)
    cand = maybe & (cosg <= -ep.oppose_cos) if maybe.size else np.zeros(len(dg), dtype=bool)
    any_cand = bool(cand.any())
    prev = state.candidate_since_s
    if any_cand:
        cand_since = np.where(cand, np.where(np.isnan(prev), t_s, prev), np.nan)
    else:
        cand_since = np.full(len(dg), np.nan)
    if not present.all():
        cand_since = np.where(present, cand_since, prev)

    active = state.active
    cooldown = state.cooldown_until_s
    release = np.zeros(len(dg), dtype=bool)
    if active.any():
        release = (
            active
            & present
            & (
                ~near
                | (dg <= trigger_min_m)
                | ((cosg > -ep.release_cos) & (dg < state.start_dist_m))
                | (t_s - state.since_s >= ep.timeout_s)
                | (lead_done & (np.arange(len(dg)) != leader))
            )
        )
        if release.any():
            active = active & ~release
            cooldown = np.where(release, t_s + ep.cooldown_s, cooldown)

    axis = state.axis
    since = state.since_s
    start_dist = state.start_dist_m
    activations = state.activations
    starts = state.starts_m
    if not ep.enabled:
        active = np.zeros_like(active)
    elif any_cand:
        start = (
            cand
            & ~active
            & ~release
            & (t_s - cand_since >= ep.confirm_s)
            & (t_s >= cooldown)
            & (activations < ep.max_activations)
        )
        if start.any() and held is not None:
            idx = np.flatnonzero(start)
            wait = idx[held(idx)]
            if wait.size:
                start = start.copy()
                start[wait] = False
                cand_since = cand_since.copy()
                cand_since[wait] = t_s
        if start.any() and q is not None:
            start, starts = _remember(ep, starts, start, q, activations)
        if start.any():
            idx = np.flatnonzero(start)
            axis = axis.copy()
            fresh = latch_axis(n_hat[idx], g_hat[idx], v[idx], preferred)
            # goal nearly straight behind the obstacle: keep turning the way we turned before
            old = axis[idx]
            weak = _norm(_project_off(g_hat[idx], n_hat[idx])) < _REUSE_BELOW
            usable = (_norm(old) > 0.5) & (_norm(_cross(old, n_hat[idx])) > 0.3)
            axis[idx] = np.where((weak & usable)[:, None], old, fresh)
            start_dist = np.where(start, dg, start_dist)
            active = active | start
            since = np.where(start, t_s, since)
            activations = activations + start
            win_ref = np.where(start, dg, win_ref)
            win_start = np.where(start, t_s, win_start)
            no_progress = no_progress & ~start
            cand_since = np.where(start, np.nan, cand_since)

    f_e = np.zeros_like(f_repulse)
    on = active & near
    if on.any():
        eff_axis = axis
        lead_axis = axis[leader]
        if float(lead_axis @ lead_axis) > 0.25:
            follower = np.ones(len(active), dtype=bool)
            follower[leader] = False
            # the leader's axis is usable unless nearly parallel to the follower's repulsion
            c = _cross(lead_axis[None, :], n_hat)
            ok = follower & (np.einsum("ik,ik->i", c, c) > 0.01)
            eff_axis = np.where(ok[:, None], lead_axis[None, :], axis)
        tangent = _cross(eff_axis, n_hat)
        tn = np.sqrt(np.einsum("ik,ik->i", tangent, tangent))
        t_hat = tangent / np.maximum(tn, _EPS)[:, None]
        # whatever of F_a + F_f pulls back along the tangent is cancelled on top (in a concave
        # trap the way out leads away from the goal for a while)
        back = np.maximum(0.0, -np.einsum("ik,ik->i", f_conservative - f_repulse, t_hat))
        mag = np.minimum(ep.k_e + ep.magnitude_ratio * fr_n + back, ep.magnitude_cap)
        on &= tn > 1e-6
        f_e = np.where(on[:, None], mag[:, None] * t_hat, 0.0)

    new = EscapeState(
        active=active,
        axis=axis,
        since_s=since,
        start_dist_m=start_dist,
        cooldown_until_s=cooldown,
        activations=activations,
        candidate_since_s=cand_since,
        window_start_s=win_start,
        window_ref_m=win_ref,
        no_progress=no_progress,
        starts_m=starts,
    )
    return new, f_e


def _remember(
    ep: EscapeParams, starts: FloatArray, start: BoolArray, q: FloatArray, activations: IntArray
) -> tuple[BoolArray, FloatArray]:
    """``start`` without the vehicles that already started ``max_repeats`` activations within
    ``memory_radius_m`` of where they are, and ``starts`` (N, K, 3) with the others' places."""
    n = q.shape[0]
    if starts.shape[0] != n:
        starts = np.full((n, 0, 3), np.nan)
    idx = np.flatnonzero(start)
    if ep.memory_radius_m > 0.0 and starts.shape[1]:
        d = starts[idx] - q[idx, None, :]
        r2 = np.einsum("kjx,kjx->kj", d, d)
        same = np.count_nonzero(r2 <= ep.memory_radius_m**2, axis=1)  # NaN rows never count
        start = start.copy()
        start[idx[same >= ep.max_repeats]] = False
        idx = np.flatnonzero(start)
    if idx.size:
        k = activations[idx].astype(int)
        if int(k.max()) >= starts.shape[1]:
            grow = np.full((n, int(k.max()) + 1 - starts.shape[1], 3), np.nan)
            starts = np.concatenate([starts, grow], axis=1)
        else:
            starts = starts.copy()
        starts[idx, k] = q[idx]
    return start, starts
