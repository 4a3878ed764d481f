"""The ideal-model simulator: q'' = u (eq. 1) for the whole swarm, in process, deterministic.

First the assembly, as on the stack (fly/phases.py ASSEMBLE): the leader holds its start and
the followers fly to their slots, the same law with the target at the leader's start, until
every vehicle is within ``tolerances.assemble_m`` of its place and slower than
``assemble_speed_m_s`` (a follower that starts far from its slot gets there before the leader
goes, not on the way); longer than ASSEMBLE_TIMEOUT_S is "not assembled", as a companion stops.
A swarm that starts in place and at rest goes at once. The trajectory and the verdict's times
start at the leader's go, as the stack's merged logs do; the assembly is summed up on its own.

Semi-implicit Euler at ``sim.dt_s``, split into substeps where the system is stiff (close to an
obstacle: ~3 k_r / rho^4; close to a neighbour), the control law re-evaluated every substep.
Stops when the swarm has arrived (every vehicle in place on average over ``tolerances.settle_s``:
companion.core.arrival.SettleWindow), at ``sim.t_max_s``, or
"stalled": when the leader has made no progress for ``sim.stall_stop_s`` and no escape is left to
try, or when the swarm as a whole (leader distance to the target plus the mean follower slot
error) has made none for ``sim.give_up_s`` (an escape that circles one cluster for ever).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from companion.core.arrival import SettleWindow, arrival
from companion.core.control import (
    advance,
    control_step,
    energy_series,
    tracking_error_series,
)
from companion.core.disturbance import Disturbance
from companion.core.params import control_params
from companion.core.types import (
    ASSEMBLE_TIMEOUT_S,
    BoolArray,
    ControlOutput,
    ControlParams,
    EscapeState,
    FloatArray,
    IntArray,
)
from companion.mission.schema import Mission
from companion.report.trajectory import Trajectory

StopReason = Literal["arrived", "t_max", "stalled", "not assembled"]


@dataclass(frozen=True, slots=True)
class Assembly:
    """The assembly before the go: how long it took [s] (0 when the swarm started in place),
    the smallest distance between any two vehicles (every pair, every step) and to an obstacle
    during it [m] (inf if none came near), and how many times two vehicles came closer than
    ``min_separation_m``."""

    duration_s: float
    min_separation_m: float
    min_clearance_m: float
    contacts: int
    assembled: bool


@dataclass(frozen=True, slots=True)
class SimResult:
    """Outcome of one simulated mission.

    trajectory:          sampled at ``sim.sample_hz`` (plus the final state)
    reached:             the swarm arrived (see ``companion.core.control.arrived``) and stayed
    time_to_goal_s:      first time of the final arrived streak [s] (None if not reached)
    stop_reason:         "arrived", "t_max" or "stalled"
    sim_time_s:          simulated time at the stop [s]
    steps:               control evaluations (substeps included)
    escape_activations:  (N,) rotating-field activations per vehicle
    escape:              "none" or "rotating", the method simulated
    min_clearance_m:     smallest vehicle-obstacle surface clearance over every step [m]
                         (inf if no vehicle ever came within P_o of an obstacle)
    min_separation_m:    smallest distance between two vehicles over every step [m]: exact
                         when below ``avoid_scan_m`` or with a complete graph (else a bound
                         from the graph neighbours)
    contacts:            times two vehicles came closer than ``min_separation_m`` after the go
    assembly:            the assembly before the go
    truth_q_m:           with estimate drift (sim.faults.pos_drift_m): the true positions at
                         the trajectory's samples (T, N, 3) [m]; the trajectory then holds the
                         estimates, what the companions log on the stack. None without drift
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
    contacts: int
    assembly: Assembly
    truth_q_m: FloatArray | None = None


def substeps(
    p: ControlParams, clearance_m: float, neighbour_m: float, dt_s: float, cap: int
) -> int:
    """How many substeps keep h * sqrt(stiffness) <= 0.3 at the current state."""
    k = p.k_t
    if clearance_m <= p.p_o_m:
        rho = max(clearance_m, p.rho_min_m)
        k += 3.0 * p.k_r / rho**4
    if math.isfinite(neighbour_m):
        r = max(neighbour_m, 1e-3)
        k += p.k_a * (1.0 + 3.0 * p.d_des_max_m**2 / (r * r)) / r
        if p.k_v > 0.0 and r < p.avoid_scan_m:
            rho = max(r - 2.0 * p.vehicle_radius_m, p.rho_min_m)
            k += 3.0 * p.k_v / rho**4
    n = math.ceil(dt_s * math.sqrt(k) / 0.3)
    return max(1, min(cap, n))


_FIELDS = ("u", "f_attract", "f_repulse", "f_formation", "f_escape", "goal_m")


class _Recorder:
    def __init__(self) -> None:
        self.t: list[float] = []
        self.q: list[FloatArray] = []
        self.v: list[FloatArray] = []
        self.active: list[BoolArray] = []
        self.f: dict[str, list[FloatArray]] = {k: [] for k in _FIELDS}

    def add(self, t: float, q: FloatArray, v: FloatArray, out: ControlOutput) -> None:
        self.t.append(t)
        self.q.append(q)
        self.v.append(v)
        self.active.append(out.escape.active)
        for k in _FIELDS:
            self.f[k].append(getattr(out, k))

    def trajectory(self, p: ControlParams, ids: tuple[str, ...]) -> Trajectory:
        q = np.stack(self.q)
        v = np.stack(self.v)
        f = {k: np.stack(x) for k, x in self.f.items()}
        return Trajectory(
            vehicle_ids=ids,
            leader=p.leader,
            t_s=np.asarray(self.t, dtype=float),
            q_m=q,
            v_m_s=v,
            u_m_s2=f["u"],
            f_attract=f["f_attract"],
            f_repulse=f["f_repulse"],
            f_formation=f["f_formation"],
            f_escape=f["f_escape"],
            escape_active=np.stack(self.active).astype(bool),
            goal_m=f["goal_m"],
            tracking_error_m=tracking_error_series(p, q),
            energy=energy_series(p, q, v),
        )


def _residual(p: ControlParams, q: FloatArray) -> float:
    """How far the swarm is from done [m]: leader to target plus the mean follower slot error."""
    e = q - (q[p.leader][None, :] + p.offsets_m)
    err = np.sqrt(np.einsum("ik,ik->i", e, e))
    d = q[p.leader] - p.target_m
    return float(np.sqrt(d @ d) + (err.sum() / max(1, p.n - 1)))


# Called at every sample with (simulated time [s], leader's distance to the target [m]).
ProgressFn = Callable[[float, float], None]


class _Minima:
    """Smallest clearance and separation over every control evaluation, and contacts: the
    times the separation went below ``min_separation_m``. ``all_pairs``: the separation of
    every pair (exact; the assembly, where followers that are not graph neighbours may cross),
    else the control step's neighbour distances (exact within ``avoid_scan_m``)."""

    def __init__(self, min_separation_m: float, all_pairs: bool = False) -> None:
        self.all_pairs = all_pairs
        self.limit = min_separation_m
        self.clearance = math.inf
        self.separation = math.inf
        self.contacts = 0
        self._below = False

    def add(
        self, p: ControlParams, out: ControlOutput, q: FloatArray, truth: bool = False
    ) -> tuple[float, float]:
        """Returns the step's (clearance, neighbour distance), what the substeps are sized on.
        ``truth``: the law saw estimates (drift), so both are measured on ``q`` itself."""
        clear = float(out.clearance_m.min())
        sep = float(out.neighbour_m.min()) if p.n > 1 else math.inf
        true_clear, seen = clear, sep
        if truth and p.m:
            gap = np.linalg.norm(q[:, None, :] - p.centers_m[None], axis=-1) - p.radii_m
            true_clear = float(gap.min()) - p.vehicle_radius_m
        if (self.all_pairs or truth) and p.n > 1:
            d = q[:, None, :] - q[None, :, :]
            iu = np.triu_indices(p.n, 1)
            pairs = float(np.sqrt(np.einsum("pk,pk->p", d[iu], d[iu])).min())
            seen = pairs if truth else min(sep, pairs)
        self.clearance = min(self.clearance, true_clear)
        self.separation = min(self.separation, seen)
        below = seen < self.limit
        self.contacts += int(below and not self._below)
        self._below = below
        return min(clear, true_clear), min(sep, seen)


def _advance(
    p: ControlParams,
    q: FloatArray,
    v: FloatArray,
    t: float,
    out: ControlOutput,
    clear: float,
    sep: float,
    mission: Mission,
    dist: Disturbance | None = None,
) -> tuple[FloatArray, FloatArray, float, ControlOutput, int]:
    """One sample period ``sim.dt_s`` in as many substeps as the state's stiffness needs;
    with a disturbance the wind pushes the true state and the law sees its estimate."""
    sim = mission.sim
    n_sub = substeps(p, clear, sep, sim.dt_s, sim.max_substeps)
    h = sim.dt_s / n_sub
    steps = 0
    for k in range(n_sub):
        if k:
            out = _step(p, q, v, t, out.escape, dist)
            steps += 1
        u = out.u if dist is None else out.u + dist.push()
        q, v = advance(p, q, v, u, h)
        t += h
    if dist is not None:
        dist.advance(sim.dt_s)
    out = _step(p, q, v, t, out.escape, dist)
    return q, v, t, out, steps + 1


def _logged(
    q: FloatArray, v: FloatArray, dist: Disturbance | None
) -> tuple[FloatArray, FloatArray]:
    """What a companion logs: its estimate of the state."""
    return (q, v) if dist is None else dist.seen(q, v)


def _step(
    p: ControlParams,
    q: FloatArray,
    v: FloatArray,
    t: float,
    escape: EscapeState,
    dist: Disturbance | None,
) -> ControlOutput:
    """The law at the state the vehicles' estimates give."""
    if dist is None:
        return control_step(p, q, v, t, escape)
    return control_step(p, *dist.seen(q, v), t, escape)


def _assembled(
    p: ControlParams, mission: Mission, q: FloatArray, v: FloatArray, start: FloatArray
) -> bool:
    """The companions' test before the go (runtime: tolerances.assemble_m / assemble_speed_m_s)."""
    tol = mission.tolerances
    err = tracking_error_series(p, q[None])[0]
    err[p.leader] = float(np.linalg.norm(q[p.leader] - start))
    speed = np.sqrt(np.einsum("ik,ik->i", v, v))
    return bool((err <= tol.assemble_m).all() and (speed <= tol.assemble_speed_m_s).all())


def assemble(
    p: ControlParams,
    mission: Mission,
    q: FloatArray,
    v: FloatArray,
    dist: Disturbance | None = None,
) -> tuple[FloatArray, FloatArray, ControlOutput, Assembly, int]:
    """Fly the assembly from (q, v): the law with the target at the leader's start and no
    escape (a companion keeps no escape state before the go: fly/control.py)."""
    start = q[p.leader].copy()
    pa = dataclasses.replace(p, target_m=start, escape=dataclasses.replace(p.escape, enabled=False))
    minima = _Minima(p.min_separation_m, all_pairs=True)
    out = control_step(pa, q, v, 0.0, EscapeState.initial(p.n))
    t, steps, eps = 0.0, 1, 1e-9
    truth = dist is not None and dist.drifts
    while True:
        clear, sep = minima.add(pa, out, q, truth)
        if _assembled(p, mission, q, v, start):
            done = True
            break
        if t >= ASSEMBLE_TIMEOUT_S - eps:
            done = False
            break
        q, v, t, out, n = _advance(pa, q, v, t, out, clear, sep, mission, dist)
        steps += n
    assembly = Assembly(t, minima.separation, minima.clearance, minima.contacts, done)
    return q, v, out, assembly, steps


def simulate(
    mission: Mission,
    *,
    escape: Literal["none", "rotating"] | None = None,
    progress: ProgressFn | None = None,
) -> SimResult:
    """Simulate ``mission`` (escape method from the file unless ``escape`` is given).

    ``progress``, if given, sees every sample (a progress bar; it must not change anything).
    """
    p = control_params(mission, escape=escape)
    sim = mission.sim
    lead = p.leader
    target = p.target_m
    q: FloatArray = np.array([v.start_m for v in mission.vehicles], dtype=float)
    v: FloatArray = np.zeros_like(q)
    disturbance = Disturbance.of(mission)
    truth = disturbance is not None and disturbance.drifts
    q, v, _, assembly, steps = assemble(p, mission, q, v, disturbance)
    t = 0.0
    rec = _Recorder()
    true_q: list[FloatArray] = []
    period = 1.0 / sim.sample_hz
    next_sample = 0.0
    arrived_since: float | None = None
    # arrival is only looked at with the leader within d* of the target (cheap gate), over
    # the last settle_s (companion.core.arrival.SettleWindow)
    goal_r2 = max(p.goal_radius_m, p.d_star_m) ** 2
    window = SettleWindow(p, mission.tolerances.settle_s)
    best = float(np.linalg.norm(q[lead] - target))
    best_t = 0.0
    progress_min = mission.escape.progress_min_m
    best_swarm, best_swarm_t = _residual(p, q), 0.0
    stop: StopReason = "t_max" if assembly.assembled else "not assembled"
    minima = _Minima(p.min_separation_m)
    eps = 1e-9
    # the go starts from the assembled state, the escape from nothing (as on the stack)
    out = _step(p, q, v, t, EscapeState.initial(p.n), disturbance)
    steps += 1
    while True:
        if t >= next_sample - eps:
            rec.add(t, *_logged(q, v, disturbance), out)
            if truth:
                true_q.append(q)
            next_sample += period
            if progress is not None:
                progress(t, float(np.linalg.norm(q[lead] - target)))
        clear, sep = minima.add(p, out, q, truth)
        if not assembly.assembled:
            break
        d = q[lead] - target
        dist2 = float(d @ d)
        in_place_now = False
        if dist2 <= goal_r2:
            # judged on what the swarm knows, its estimates (as the companions do on the stack)
            q_e, v_e = (q, v) if disturbance is None else disturbance.seen(q, v)
            now = arrival(p, q_e, v_e)
            in_place_now = now.arrived
            if window.add(t, now, v_e).all():
                arrived_since = t - mission.tolerances.settle_s  # when that window began
                stop = "arrived"
                break
        else:
            window.reset()
        dist = math.sqrt(dist2)
        if dist < best - progress_min:
            best, best_t = dist, t
        if t - best_t >= sim.stall_stop_s:
            esc_left = p.escape.enabled and (
                int(out.escape.activations[lead]) < p.escape.max_activations
                or bool(out.escape.active[lead])
            )
            if not esc_left:
                stop = "stalled"
                break
        res = _residual(p, q)
        if res < best_swarm - progress_min:
            best_swarm, best_swarm_t = res, t
        if t - best_swarm_t >= sim.give_up_s and not in_place_now:
            stop = "stalled"
            break
        if t >= sim.t_max_s - eps:
            break
        q, v, t, out, n = _advance(p, q, v, t, out, clear, sep, mission, disturbance)
        steps += n
    if rec.t[-1] < t - eps:
        rec.add(t, *_logged(q, v, disturbance), out)
        if truth:
            true_q.append(q)
    reached = stop == "arrived"
    return SimResult(
        trajectory=rec.trajectory(p, mission.vehicle_ids),
        reached=reached,
        time_to_goal_s=arrived_since if reached else None,
        stop_reason=stop,
        sim_time_s=t,
        steps=steps,
        escape_activations=out.escape.activations.copy(),
        escape=escape if escape is not None else mission.escape.method,
        min_clearance_m=minima.clearance,
        min_separation_m=minima.separation,
        contacts=minima.contacts,
        assembly=assembly,
        truth_q_m=np.stack(true_q) if truth else None,
    )
