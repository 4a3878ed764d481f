"""Merge the per-vehicle logs of one run into the swarm Trajectory the reports read."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from companion.core.control import goals, tracking_errors
from companion.core.params import control_params
from companion.mission import Mission
from companion.report.trajectory import Trajectory

FloatArray = np.ndarray


def load_samples(folder: Path) -> dict[str, np.ndarray] | None:
    path = folder / "samples.npz"
    if not path.exists():
        return None
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def go_time(samples: dict[str, np.ndarray]) -> float | None:
    """Swarm-clock time of the first sample in the go phase."""
    names = [str(x) for x in samples["phase_names"]]
    if "go" not in names:
        return None
    idx = np.flatnonzero(samples["phase"] == names.index("go"))
    return float(samples["t_s"][idx[0]]) if idx.size else None


def merge_logs(
    mission: Mission, vehicle_dirs: dict[str, Path], *, sample_hz: float = 20.0
) -> Trajectory | None:
    """The swarm trajectory from the leader's go phase on, sampled at ``sample_hz`` on the
    swarm clock; each vehicle's log is interpolated onto that grid (held at its ends).
    None when the leader never reached the go phase."""
    ids = mission.vehicle_ids
    lead = mission.leader_index
    logs = {vid: load_samples(vehicle_dirs[vid]) for vid in ids}
    lead_log = logs[ids[lead]]
    if lead_log is None or lead_log["t_s"].size == 0:
        return None
    t0 = go_time(lead_log)
    if t0 is None:
        return None
    t_end = float(lead_log["t_s"][-1])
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
