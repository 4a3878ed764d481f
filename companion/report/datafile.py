"""The trajectory data file: a self-describing .npz (and a tidy .csv) that numpy/pandas users open.

trajectory.npz holds one named array per Trajectory field (same names, same shapes), the
vehicle ids as a unicode array, and ``metadata``: a JSON string with the format version, frame,
units and shape of every array, the mission name and origin. It needs no pickle:
``numpy.load(path)`` opens it. ``tidy_columns`` turns it into one row per (sample, vehicle),
which ``pandas.DataFrame(tidy_columns(load_trajectory(path)))`` takes as is.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from companion.report.trajectory import FloatArray, Trajectory

FORMAT = "iapf-trajectory"
FORMAT_VERSION = 1
FRAME = "mission ENU: x east, y north, z up, origin at the mission's geodetic origin"

# name -> (unit, axes) for every array field of Trajectory
ARRAYS: dict[str, tuple[str, str]] = {
    "t_s": ("s", "(T,) sample time from the start of the go phase"),
    "q_m": ("m", "(T, N, 3) position"),
    "v_m_s": ("m/s", "(T, N, 3) velocity"),
    "u_m_s2": ("m/s^2", "(T, N, 3) commanded saturated acceleration"),
    "f_attract": ("m/s^2", "(T, N, 3) attraction to target (leader) or slot (followers)"),
    "f_repulse": ("m/s^2", "(T, N, 3) sum of obstacle repulsions"),
    "f_formation": ("m/s^2", "(T, N, 3) sum of pairwise formation forces"),
    "f_escape": ("m/s^2", "(T, N, 3) rotating-field force, zero when inactive"),
    "escape_active": ("bool", "(T, N) rotating field on"),
    "goal_m": ("m", "(T, N, 3) target (leader) or formation slot (followers)"),
    "tracking_error_m": ("m", "(T, N) ||q_i - s_i|| for followers, NaN for the leader"),
    "energy": ("m^2/s^2", "(T,) Lyapunov function of eq. 18, NaN where not computed"),
}

# Rows above this many (samples x vehicles) skip the CSV (the npz has everything anyway).
MAX_CSV_ROWS = 1_000_000


def save_trajectory(
    path: Path, trajectory: Trajectory, *, metadata: Mapping[str, Any] | None = None
) -> None:
    """Write ``trajectory`` to ``path`` (.npz, compressed); ``metadata`` is added to the JSON."""
    meta: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "frame": FRAME,
        "vehicle_ids": list(trajectory.vehicle_ids),
        "leader": trajectory.leader,
        "leader_id": trajectory.vehicle_ids[trajectory.leader],
        "arrays": {name: {"unit": u, "axes": a} for name, (u, a) in ARRAYS.items()},
        "exact_min_separation_m": trajectory.exact_min_separation_m,
        "exact_min_clearance_m": trajectory.exact_min_clearance_m,
    }
    meta.update(metadata or {})
    arrays: dict[str, Any] = {name: np.asarray(getattr(trajectory, name)) for name in ARRAYS}
    arrays["vehicle_ids"] = np.array(trajectory.vehicle_ids, dtype=np.str_)
    arrays["leader"] = np.array(trajectory.leader, dtype=np.int64)
    arrays["metadata"] = np.array(json.dumps(meta, sort_keys=True))
    with path.open("wb") as fh:
        np.savez_compressed(fh, **arrays)


def load_trajectory(path: Path) -> tuple[Trajectory, dict[str, Any]]:
    """Read a file written by ``save_trajectory``: the Trajectory and its metadata dict."""
    with np.load(path, allow_pickle=False) as data:
        meta: dict[str, Any] = json.loads(str(data["metadata"]))
        fields: dict[str, Any] = {name: data[name].copy() for name in ARRAYS}
        ids = tuple(str(x) for x in data["vehicle_ids"])
        leader = int(data["leader"])
    fields["escape_active"] = fields["escape_active"].astype(bool)
    trajectory = Trajectory(
        vehicle_ids=ids,
        leader=leader,
        exact_min_separation_m=meta.get("exact_min_separation_m"),
        exact_min_clearance_m=meta.get("exact_min_clearance_m"),
        **fields,
    )
    return trajectory, meta


def tidy_columns(trajectory: Trajectory) -> dict[str, Any]:
    """One row per (sample, vehicle), sample-major: a dict of equal-length 1-D columns."""
    tr = trajectory
    t_count, n = tr.n_samples, tr.n_vehicles
    cols: dict[str, Any] = {
        "t_s": np.repeat(tr.t_s, n),
        "vehicle": np.tile(np.array(tr.vehicle_ids, dtype=np.str_), t_count),
        "is_leader": np.tile(np.arange(n) == tr.leader, t_count),
    }

    def xyz(prefix: str, unit: str, arr: FloatArray) -> None:
        flat = arr.reshape(t_count * n, 3)
        for k, axis in enumerate("xyz"):
            cols[f"{prefix}{axis}_{unit}"] = flat[:, k]

    xyz("", "m", tr.q_m)
    xyz("v", "m_s", tr.v_m_s)
    xyz("u", "m_s2", tr.u_m_s2)
    xyz("goal_", "m", tr.goal_m)
    for name in ("f_attract", "f_repulse", "f_formation", "f_escape"):
        xyz(f"{name}_", "m_s2", getattr(tr, name))
    cols["escape_active"] = tr.escape_active.reshape(-1).astype(bool)
    cols["tracking_error_m"] = tr.tracking_error_m.reshape(-1)
    return cols


def save_csv(path: Path, trajectory: Trajectory) -> bool:
    """Write the tidy table as CSV; returns False (and writes nothing) above MAX_CSV_ROWS."""
    if trajectory.n_samples * trajectory.n_vehicles > MAX_CSV_ROWS:
        return False
    cols = tidy_columns(trajectory)
    names = list(cols)
    rows = zip(*(_formatted(cols[name]) for name in names), strict=True)
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(names)
        writer.writerows(rows)
    return True


def _formatted(column: Any) -> list[str]:
    arr = np.asarray(column)
    if arr.dtype == np.bool_:
        return ["1" if x else "0" for x in arr]
    if arr.dtype.kind == "f":
        return ["" if not np.isfinite(x) else f"{x:.6g}" for x in arr.tolist()]
    return [str(x) for x in arr.tolist()]
