"""The 3-D rotating field (eq. 14-16, made well defined) and its stall / no-progress detector.

Per vehicle, with N_hat the unit resultant repulsion and g_hat the unit goal direction:
- trigger: an obstacle within P_o, not at the goal, goal opposed by the repulsion
  (N_hat . g_hat <= -oppose_cos), and stalled (|F| <= eta and |v| <= stall speed) or no
  progress toward the goal over the last window; it must hold for ``confirm_s``; not during
  the cool-down, and at most ``max_activations`` times;
- on activation the rotation axis k = N_hat x t0 is latched, t0 = g_hat projected on the plane
  perpendicular to N_hat (else the velocity's projection, else the formation's left, else up);
  a follower turns about the leader's axis when the leader has one;
- while active F_e = min(k_e + ratio |F_r|, cap) * unit(k x N_hat): perpendicular to the
  repulsion, circling the obstacle one way;
- release: no obstacle in range, the goal no longer opposed (N_hat . g_hat > -release_cos),
  or the timeout; then the cool-down starts.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from companion.core.types import BoolArray, EscapeParams, EscapeState, FloatArray

_EPS = 1e-9


def _norm(x: FloatArray) -> FloatArray:
    return np.sqrt(np.einsum("...k,...k->...", x, x))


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
    axis, _ = _unit(np.cross(n_hat, t0))
    return axis


def update_escape(
    ep: EscapeParams,
    state: EscapeState,
    *,
    t_s: float,
    v: FloatArray,
    to_goal: FloatArray,
    f_repulse: FloatArray,
    f_conservative: FloatArray,
    goal_tol_m: FloatArray,
    leader: int,
    present: BoolArray,
    preferred: FloatArray,
) -> tuple[EscapeState, FloatArray]:
    """Advance the detector to time ``t_s`` and return (new state, F_e (N, 3) [m/s^2]).

    to_goal (N, 3) = goal - q [m]; f_conservative = F_a + F_r + F_f; goal_tol_m (N,) is the
    "at goal" radius (goal radius for the leader, slot tolerance for followers).
    """
    n_hat, fr_n = _unit(f_repulse)
    g_hat, dg = _unit(to_goal)
    near = present & (fr_n > 1e-9)
    cosg = np.einsum("ik,ik->i", n_hat, g_hat)
    opposed = near & (cosg <= -ep.oppose_cos)
    stalled = (_norm(f_conservative) <= ep.eta) & (_norm(v) <= ep.stall_speed)

    # no-progress windows
    ref = np.where(np.isnan(state.window_ref_m), dg, state.window_ref_m)
    done = present & (t_s - state.window_start_s >= ep.progress_window_s)
    no_progress = np.where(done, (ref - dg) < ep.progress_min_m, state.no_progress)
    window_ref = np.where(done, dg, ref)
    window_start = np.where(done, t_s, state.window_start_s)

    cand = near & (dg > goal_tol_m) & opposed & (stalled | no_progress)
    cand_since = np.where(
        cand, np.where(np.isnan(state.candidate_since_s), t_s, state.candidate_since_s), np.nan
    )

    active = state.active.copy()
    cooldown = state.cooldown_until_s.copy()
    release = (
        present
        & active
        & (~near | (cosg > -ep.release_cos) | (t_s - state.since_s >= ep.timeout_s))
    )
    active &= ~release
    cooldown = np.where(release, t_s + ep.cooldown_s, cooldown)

    axis = state.axis.copy()
    since = state.since_s.copy()
    activations = state.activations.copy()
    if ep.enabled:
        start = (
            cand
            & ~active
            & ~release
            & (t_s - cand_since >= ep.confirm_s)
            & (t_s >= cooldown)
            & (activations < ep.max_activations)
        )
        if start.any():
            idx = np.flatnonzero(start)
            axis[idx] = latch_axis(n_hat[idx], g_hat[idx], v[idx], preferred)
            active[idx] = True
            since[idx] = t_s
            activations[idx] += 1
            window_ref = window_ref.copy()
            window_ref[idx] = dg[idx]
            window_start = window_start.copy()
            window_start[idx] = t_s
            no_progress = no_progress.copy()
            no_progress[idx] = False
            cand_since = cand_since.copy()
            cand_since[idx] = np.nan
    else:
        active[:] = False

    # keep absent vehicles' state as it was
    keep = ~present
    if keep.any():
        active[keep] = state.active[keep]
        window_ref[keep] = state.window_ref_m[keep]
        window_start[keep] = state.window_start_s[keep]
        no_progress[keep] = state.no_progress[keep]
        cand_since[keep] = state.candidate_since_s[keep]

    f_e = np.zeros_like(f_repulse)
    if active.any():
        eff_axis = axis.copy()
        lead_axis = axis[leader]
        if _norm(lead_axis) > 0.5:
            follower = np.ones(len(active), dtype=bool)
            follower[leader] = False
            # the leader's axis is usable unless nearly parallel to the follower's repulsion
            ok = follower & (_norm(np.cross(lead_axis[None, :], n_hat)) > 0.1)
            eff_axis[ok] = lead_axis
        tangent, tn = _unit(np.cross(eff_axis, n_hat))
        mag = np.minimum(ep.k_e + ep.magnitude_ratio * fr_n, ep.magnitude_cap)
        on = active & near & (tn > 1e-6)
        f_e = np.where(on[:, None], mag[:, None] * tangent, 0.0)

    new = replace(
        state,
        active=active,
        axis=axis,
        since_s=since,
        cooldown_until_s=cooldown,
        activations=activations,
        candidate_since_s=cand_since,
        window_start_s=window_start,
        window_ref_m=window_ref,
        no_progress=no_progress,
    )
    return new, f_e
