"""Hand-made trajectories with known answers, for testing the report without the simulator."""

from __future__ import annotations

import numpy as np

from companion.report.trajectory import FloatArray, Trajectory


def make_trajectory(
    q_m: FloatArray,
    t_s: FloatArray | None = None,
    *,
    leader: int = 0,
    escape_active: np.ndarray | None = None,
    tracking_error_m: FloatArray | None = None,
    goal_m: FloatArray | None = None,
    ids: tuple[str, ...] | None = None,
) -> Trajectory:
    """A Trajectory with positions ``q_m`` (T, N, 3); the rest derived or zero."""
    q = np.asarray(q_m, dtype=np.float64)
    t_count, n, _ = q.shape
    t = np.arange(t_count, dtype=np.float64) if t_s is None else np.asarray(t_s, dtype=np.float64)
    v = np.gradient(q, t, axis=0) if t_count > 1 else np.zeros_like(q)
    zeros = np.zeros_like(q)
    goal = q.copy() if goal_m is None else np.asarray(goal_m, dtype=np.float64)
    if tracking_error_m is None:
        te = np.linalg.norm(q - goal, axis=-1)
        te[:, leader] = np.nan
    else:
        te = np.asarray(tracking_error_m, dtype=np.float64)
    active = (
        np.zeros((t_count, n), dtype=bool) if escape_active is None else np.asarray(escape_active)
    )
    return Trajectory(
        vehicle_ids=ids or tuple(["L"] + [f"F{i}" for i in range(1, n)]),
        leader=leader,
        t_s=t,
        q_m=q,
        v_m_s=v,
        u_m_s2=zeros.copy(),
        f_attract=zeros.copy(),
        f_repulse=zeros.copy(),
        f_formation=zeros.copy(),
        f_escape=zeros.copy(),
        escape_active=active.astype(bool),
        goal_m=goal,
        tracking_error_m=te,
        energy=np.full(t_count, np.nan),
    )


def detour_swarm(samples: int = 300) -> Trajectory:
    """Six vehicles in a triangle flying 0 -> 200 m east with a bump north around x = 100."""
    t = np.linspace(0.0, 60.0, samples)
    x = 200.0 * t / 60.0
    bump = np.exp(-(((x - 100.0) / 30.0) ** 2))
    lead = np.stack([x, 30.0 * bump, np.full_like(x, 20.0)], axis=-1)
    offsets = np.array(
        [[0, 0, 0], [-8.66, 5, 0], [-8.66, -5, 0], [-17.3, 10, 0], [-17.3, 0, 0], [-17.3, -10, 0]]
    )
    goal = lead[:, None, :] + offsets[None]
    wobble = (0.4 * np.sin(t) * bump)[:, None, None] * np.array([0.0, 1.0, 0.0])
    q = goal + wobble
    q[:, 0] = lead
    active = np.zeros((samples, 6), dtype=bool)
    active[samples // 3 : samples // 2] = True
    return make_trajectory(q, t, escape_active=active, goal_m=goal)
