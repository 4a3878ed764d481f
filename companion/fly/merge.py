"""Merge the per-vehicle logs of one run into the swarm Trajectory the reports read."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from companion.core.control import goals, tracking_errors
from companion.core.params import control_params
from companion.fly.log import load_samples  # samples.npz, or the parts of a killed companion
from companion.mission import Mission
from companion.report.trajectory import Trajectory

FloatArray = np.ndarray


def _in_phase(samples: dict[str, np.ndarray], phase: str) -> np.ndarray | None:
    """Per sample, whether it is in ``phase``; None when the log never names it."""
    names = [str(x) for x in samples["phase_names"]]
    return samples["phase"] == names.index(phase) if phase in names else None


def phase_time(samples: dict[str, np.ndarray], phase: str) -> float | None:
    """Swarm-clock time of the first sample in ``phase``."""
    inside = _in_phase(samples, phase)
    idx = np.flatnonzero(inside) if inside is not None else np.empty(0, dtype=int)
    return float(samples["t_s"][idx[0]]) if idx.size else None


def phase_end(samples: dict[str, np.ndarray], phase: str) -> float | None:
    """Swarm-clock time of the last sample of the first stretch in ``phase``."""
    inside = _in_phase(samples, phase)
    idx = np.flatnonzero(inside) if inside is not None else np.empty(0, dtype=int)
    if inside is None or idx.size == 0:
        return None
    after = np.flatnonzero(~inside[idx[0] :])
    last = idx[0] + (after[0] - 1 if after.size else inside.size - 1 - idx[0])
    return float(samples["t_s"][last])


def go_time(samples: dict[str, np.ndarray]) -> float | None:
    """Swarm-clock time of the first sample in the go phase."""
    return phase_time(samples, "go")


#: a vehicle's log that stops this long before the swarm's [s] ended with its companion
LOG_GAP_S = 1.0


def merge_logs(
    mission: Mission, vehicle_dirs: dict[str, Path], *, sample_hz: float = 20.0
) -> Trajectory | None:
    """The swarm trajectory from the leader's go phase to the end of its arrived phase (the
    mission, and the moment every vehicle stays in place after it, so the settle window on
    the logs sees the arrival the companions declared; what the vehicles do in their
    autopilots' hold afterwards is not part of it: PX4's estimate wanders about 0.5 m there),
    or to its last sample, on a ``sample_hz`` grid of the swarm
    clock; each vehicle's log is interpolated onto that grid (held at its start). A log that
    ends more than LOG_GAP_S before the grid does (its companion died) is NaN from there on: a
    vehicle nobody knows the position of is not counted as standing at its last sample (that
    counted contacts with a place the vehicle had long left). None when the leader never
    reached the go phase."""
    ids = mission.vehicle_ids
    lead = mission.leader_index
    logs = {vid: load_samples(vehicle_dirs[vid]) for vid in ids}
    lead_log = logs[ids[lead]]
    if lead_log is None or lead_log["t_s"].size == 0:
        return None
    t0 = go_time(lead_log)
    if t0 is None:
        return None
    arrived = phase_end(lead_log, "arrived")
    t_end = float(lead_log["t_s"][-1]) if arrived is None else arrived
    grid = np.arange(t0, t_end + 1e-9, 1.0 / sample_hz)
    if grid.size < 2:
        return None
    n, tn = len(ids), grid.size

    def field3(name: str) -> FloatArray:
        out = np.zeros((tn, n, 3))
        for j, vid in enumerate(ids):
            s = logs[vid]
            if s is None or s["t_s"].size == 0:
                out[:, j] = np.nan
                continue
            for k in range(3):
                out[:, j, k] = np.interp(grid, s["t_s"], s[name][:, k])
            out[grid > float(s["t_s"][-1]) + LOG_GAP_S, j] = np.nan
        return out

    q = field3("q_m")
    v = field3("v_m_s")
    active = np.zeros((tn, n), dtype=bool)
    for j, vid in enumerate(ids):
        s = logs[vid]
        if s is not None and s["t_s"].size:
            k = np.clip(np.searchsorted(s["t_s"], grid, side="right") - 1, 0, s["t_s"].size - 1)
            active[:, j] = s["escape_active"][k]
    p = control_params(mission)
    goal = np.stack([goals(p, q[k]) for k in range(tn)])
    err = np.stack([tracking_errors(p, q[k]) for k in range(tn)])
    return Trajectory(
        vehicle_ids=ids,
        leader=lead,
        t_s=grid - t0,
        q_m=q,
        v_m_s=v,
        u_m_s2=field3("u_m_s2"),
        f_attract=field3("f_attract"),
        f_repulse=field3("f_repulse"),
        f_formation=field3("f_formation"),
        f_escape=field3("f_escape"),
        escape_active=active,
        goal_m=goal,
        tracking_error_m=err,
        energy=np.full(tn, np.nan),
    )


def companion_outcome(folder: Path) -> str | None:
    """A companion's own last word on how it ended (its events.jsonl "end" event), also when
    it could not publish it (the bus was down)."""
    ends = [e for e in read_events(folder) if e.get("event") == "end"]
    outcome = ends[-1].get("outcome") if ends else None
    return outcome if isinstance(outcome, str) else None


def read_events(folder: Path) -> list[dict[str, object]]:
    path = folder / "events.jsonl"
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            continue
    return out


def flight_stats(mission: Mission, vehicle_dirs: dict[str, Path]) -> dict[str, Any]:
    """What the go-phase summary does not show, from the companions' own logs:

    - ``min_separation_all_phases_m`` / ``collisions_all_phases``: the smallest distance
      between any two vehicles over every streamed sample (assembly included; samples of
      different vehicles paired on the swarm clock within half a control period), and how
      many distinct approaches came below ``limits.min_separation_m``;
    - ``leader_overshoot_m``: how far the leader went past the target along start -> target;
    - ``velocity_error_m_s``: per vehicle, median and p95 of |v - v_setpoint| in the go phase
      (how closely the autopilot follows what it is sent).
    """
    ids = mission.vehicle_ids
    logs = {vid: load_samples(vehicle_dirs[vid]) for vid in ids}
    out: dict[str, Any] = {}
    vel_err: dict[str, dict[str, float]] = {}
    for vid, s in logs.items():
        if s is None or s["t_s"].size == 0:
            continue
        names = [str(x) for x in s["phase_names"]]
        if "go" in names:
            g = s["phase"] == names.index("go")
            if g.any():
                e = np.linalg.norm(s["v_m_s"][g] - s["vel_sp_m_s"][g], axis=1)
                vel_err[vid] = {"median": float(np.median(e)), "p95": float(np.percentile(e, 95))}
    out["velocity_error_m_s"] = vel_err
    lead = logs[ids[mission.leader_index]]
    if lead is not None and lead["t_s"].size:
        start = np.asarray(mission.vehicles[mission.leader_index].start_m, dtype=float)
        target = np.asarray(mission.target_m, dtype=float)
        axis = (target - start) / max(float(np.linalg.norm(target - start)), 1e-9)
        out["leader_overshoot_m"] = max(0.0, float(((lead["q_m"] - target) @ axis).max()))
    present = [s for s in logs.values() if s is not None and s["t_s"].size]
    if len(present) >= 2:
        t0 = min(float(s["t_s"][0]) for s in present)
        t1 = max(float(s["t_s"][-1]) for s in present)
        grid = np.arange(t0, t1, 0.05)
        q = np.full((grid.size, len(present), 3), np.nan)
        for j, s in enumerate(present):
            k = np.clip(np.searchsorted(s["t_s"], grid), 1, s["t_s"].size - 1)
            near = np.where(np.abs(s["t_s"][k] - grid) < np.abs(s["t_s"][k - 1] - grid), k, k - 1)
            ok = np.abs(s["t_s"][near] - grid) <= 0.05
            q[ok, j] = s["q_m"][near[ok]]
        d = np.linalg.norm(q[:, :, None, :] - q[:, None, :, :], axis=-1)
        iu = np.triu_indices(len(present), 1)
        pair = d[:, iu[0], iu[1]]
        closest = np.nanmin(pair, axis=1, initial=np.inf)
        out["min_separation_all_phases_m"] = float(np.min(closest))
        below = closest < mission.limits.min_separation_m
        starts = np.diff(below.astype(np.int8)) == 1
        out["collisions_all_phases"] = int(np.count_nonzero(starts)) + int(below[0])
    return out
