"""The ideal-model simulator: q'' = u (eq. 1) for the whole swarm, in process, deterministic.

Semi-implicit Euler at ``sim.dt_s``, split into substeps where the system is stiff (close to an
obstacle: ~3 k_r / rho^4; close to a neighbour), the control law re-evaluated every substep.
Stops when the swarm has arrived and stayed so for ``sim.settle_s``, at ``sim.t_max_s``, or when
the leader has made no progress for ``sim.stall_stop_s`` and no escape is left to try.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from companion.core.control import advance, arrived, control_step, energy, tracking_errors
from companion.core.params import control_params
from companion.core.types import ControlOutput, ControlParams, EscapeState, FloatArray, IntArray
from companion.mission.schema import Mission
from companion.report.trajectory import Trajectory

StopReason = Literal["arrived", "t_max", "stalled"]


@dataclass(frozen=True, slots=True)
class SimResult:
    """Outcome of one simulated mission.

    trajectory:          sampled at ``sim.sample_hz`` (plus the first and last state)
    reached:             the swarm arrived (see ``companion.core.control.arrived``)
    time_to_goal_s:      first time of the final arrived streak [s] (None if not reached)
    stop_reason:         "arrived", "t_max" or "stalled"
    sim_time_s:          simulated time at the stop [s]
    steps:               control evaluations (substeps included)
    escape_activations:  (N,) rotating-field activations per vehicle
    escape:              "none" or "rotating", the method simulated
    min_clearance_m:     smallest vehicle-obstacle surface clearance over every step [m]
    min_separation_m:    smallest distance between graph neighbours over every step [m]
    """

    trajectory: Trajectory
    reached: bool
    time_to_goal_s: float | None
    stop_reason: StopReason
    sim_time_s: float
    steps: int
    escape_activations: IntArray
    escape: str
    min_clearance_m: float
    min_separation_m: float


def substeps(p: ControlParams, out: ControlOutput, dt_s: float, max_substeps: int) -> int:
    """How many substeps keep h * sqrt(stiffness) <= 0.3 at the current state."""
    rho = max(float(np.min(out.clearance_m)) if out.clearance_m.size else math.inf, p.rho_min_m)
    k = p.k_t
    if rho <= p.p_o_m:
        k += 3.0 * p.k_r / rho**4
    r = float(np.min(out.neighbour_m)) if out.neighbour_m.size else math.inf
    if math.isfinite(r):
        d = float(np.max(p.d_des_m))
        r = max(r, 1e-3)
        k += p.k_a * (1.0 + 3.0 * d * d / (r * r)) / r
    n = math.ceil(dt_s * math.sqrt(k) / 0.3)
    return max(1, min(max_substeps, n))


class _Recorder:
    def __init__(self) -> None:
        self.rows: dict[str, list[FloatArray]] = {
            k: []
            for k in (
                "t_s",
                "q_m",
                "v_m_s",
                "u_m_s2",
                "f_attract",
                "f_repulse",
                "f_formation",
                "f_escape",
                "escape_active",
                "goal_m",
                "tracking_error_m",
                "energy",
            )
        }

    def add(
        self, p: ControlParams, t: float, q: FloatArray, v: FloatArray, out: ControlOutput
    ) -> None:
        r = self.rows
        r["t_s"].append(np.asarray(t))
        r["q_m"].append(q.copy())
        r["v_m_s"].append(v.copy())
        r["u_m_s2"].append(out.u)
        r["f_attract"].append(out.f_attract)
        r["f_repulse"].append(out.f_repulse)
        r["f_formation"].append(out.f_formation)
        r["f_escape"].append(out.f_escape)
        r["escape_active"].append(out.escape.active.copy())
        r["goal_m"].append(out.goal_m)
        r["tracking_error_m"].append(tracking_errors(p, q))
        r["energy"].append(np.asarray(energy(p, q, v)))

    def trajectory(self, ids: tuple[str, ...], leader: int) -> Trajectory:
        s = {k: np.stack(v) for k, v in self.rows.items()}
        return Trajectory(
            vehicle_ids=ids,
            leader=leader,
            t_s=s["t_s"].astype(float),
            q_m=s["q_m"],
            v_m_s=s["v_m_s"],
            u_m_s2=s["u_m_s2"],
            f_attract=s["f_attract"],
            f_repulse=s["f_repulse"],
            f_formation=s["f_formation"],
            f_escape=s["f_escape"],
            escape_active=s["escape_active"].astype(bool),
            goal_m=s["goal_m"],
            tracking_error_m=s["tracking_error_m"],
            energy=s["energy"].astype(float),
        )


def simulate(mission: Mission, *, escape: Literal["none", "rotating"] | None = None) -> SimResult:
    """Simulate ``mission`` (escape method from the file unless ``escape`` is given)."""
    p = control_params(mission, escape=escape)
    sim = mission.sim
    q: FloatArray = np.array([v.start_m for v in mission.vehicles], dtype=float)
    v: FloatArray = np.zeros_like(q)
    esc = EscapeState.initial(p.n)
    t = 0.0
    steps = 0
    rec = _Recorder()
    period = 1.0 / sim.sample_hz
    next_sample = 0.0
    arrived_since: float | None = None
    best = float(np.linalg.norm(q[p.leader] - p.target_m))
    best_t = 0.0
    stop: StopReason = "t_max"
    min_clear = math.inf
    min_sep = math.inf
    eps = 1e-9
    out = control_step(p, q, v, t, esc)
    while True:
        if t >= next_sample - eps:
            rec.add(p, t, q, v, out)
            next_sample += period
        min_clear = min(min_clear, float(np.min(out.clearance_m)))
        min_sep = min(min_sep, float(np.min(out.neighbour_m)))
        if arrived(p, q, v):
            if arrived_since is None:
                arrived_since = t
            if t - arrived_since >= sim.settle_s - eps:
                stop = "arrived"
                break
        else:
            arrived_since = None
        dist = float(np.linalg.norm(q[p.leader] - p.target_m))
        if dist < best - mission.escape.progress_min_m:
            best, best_t = dist, t
        no_escape_left = (not p.escape.enabled) or (
            int(out.escape.activations[p.leader]) >= p.escape.max_activations
            and not bool(out.escape.active[p.leader])
        )
        if no_escape_left and t - best_t >= sim.stall_stop_s:
            stop = "stalled"
            break
        if t >= sim.t_max_s - eps:
            break
        n_sub = substeps(p, out, sim.dt_s, sim.max_substeps)
        h = sim.dt_s / n_sub
        for k in range(n_sub):
            if k:
                out = control_step(p, q, v, t, esc)
                steps += 1
            q, v = advance(p, q, v, out.u, h)
            esc = out.escape
            t += h
        out = control_step(p, q, v, t, esc)
        esc = out.escape
        steps += 1
    if rec.rows["t_s"] and float(rec.rows["t_s"][-1]) < t - eps:
        rec.add(p, t, q, v, out)
    reached = stop == "arrived"
    return SimResult(
        trajectory=rec.trajectory(mission.vehicle_ids, p.leader),
        reached=reached,
        time_to_goal_s=arrived_since if reached else None,
        stop_reason=stop,
        sim_time_s=t,
        steps=steps,
        escape_activations=out.escape.activations.copy(),
        escape=escape if escape is not None else mission.escape.method,
        min_clearance_m=min_clear,
        min_separation_m=min_sep,
    )
