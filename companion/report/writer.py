"""Write a run's report folder: summary.json, trajectory.npz/.csv and the PNG plots."""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pymap3d

from companion.mission.schema import Mission
from companion.report.datafile import save_csv, save_trajectory
from companion.report.metrics import Scene, compute_summary, true_safety
from companion.report.plots import write_plots
from companion.report.trajectory import BoolArray, Trajectory

log = logging.getLogger(__name__)

if TYPE_CHECKING:
    from companion.core.arrival import Arrival

SUMMARY_VERSION = 1
SIGNIFICANT_DIGITS = 6  # of every float in summary.json (mm on km, 1e-6 of a ratio)
# Every file a report folder can hold (others in the folder are left alone).
REPORT_FILES = frozenset(
    {
        "summary.json",
        "trajectory.npz",
        "trajectory.csv",
        "trajectories_3d.png",
        "top_view.png",
        "side_view.png",
        "tracking_errors.png",
        "escape.png",
    }
)

# (trajectory, mission) -> (T,) bool: the mission's arrived test on every sample.
ArrivedFn = Callable[[Trajectory, Mission], BoolArray]


def scene_from_mission(mission: Mission) -> Scene:
    """The geometry the metrics need: target, every ball (explicit and generated), radii."""
    balls = mission.balls
    return Scene(
        target_m=np.array(mission.target_m, dtype=np.float64),
        obstacle_centres_m=np.array([b.center_m for b in balls], dtype=np.float64).reshape(-1, 3),
        obstacle_radii_m=np.array([b.radius_m for b in balls], dtype=np.float64),
        vehicle_radius_m=float(mission.limits.vehicle_radius_m),
        min_separation_m=float(mission.limits.min_separation_m),
    )


def arrived_on_samples(trajectory: Trajectory, mission: Mission) -> BoolArray:
    """The core's arrival (companion.core.arrival) at every sample: every vehicle in place
    over the ``tolerances.settle_s`` that ends there (SettleWindow), as the simulator and the
    leader's companion judge it."""
    return _settled_on_samples(trajectory, mission, strict=False)


def strict_on_samples(trajectory: Trajectory, mission: Mission) -> BoolArray:
    """``arrived_on_samples`` with no obstructed allowance: every vehicle strictly within its
    tolerance (and slow) over the ``tolerances.settle_s`` that ends at the sample. The same
    window as the arrival, so a swarm that arrives strictly is a strict success however its
    last sample looks (a gust after the arrival does not undo it)."""
    return _settled_on_samples(trajectory, mission, strict=True)


def _settled_on_samples(trajectory: Trajectory, mission: Mission, *, strict: bool) -> BoolArray:
    from companion.core.arrival import SettleWindow, arrival
    from companion.core.params import control_params

    p = control_params(mission)
    window = SettleWindow(p, mission.tolerances.settle_s)
    # strict: no vehicle's goal gets the obstacle geometry, so none has an allowance
    rows = np.zeros(0, dtype=np.int64) if strict else None
    out = np.zeros(trajectory.n_samples, dtype=bool)
    for k in range(trajectory.n_samples):
        q, v = trajectory.q_m[k], trajectory.v_m_s[k]
        out[k] = bool(window.add(float(trajectory.t_s[k]), arrival(p, q, v, rows=rows), v).all())
    return out


def _final_arrival(trajectory: Trajectory, mission: Mission) -> Arrival | None:
    """The core's arrival verdict on the last sample (vehicles without finite data absent)."""
    from companion.core.arrival import arrival
    from companion.core.params import control_params

    if trajectory.n_samples == 0:
        return None
    q = trajectory.q_m[-1]
    v = trajectory.v_m_s[-1]
    present = np.isfinite(q).all(axis=1) & np.isfinite(v).all(axis=1)
    qz = np.where(present[:, None], q, 0.0)
    vz = np.where(present[:, None], v, 0.0)
    return arrival(control_params(mission), qz, vz, present)


def obstructed_slots(trajectory: Trajectory, mission: Mission) -> list[str]:
    """Followers that ended (last sample) at an obstructed slot: outside the slot tolerance
    but at the nearest point the obstacle lets them reach (companion.core.arrival)."""
    a = _final_arrival(trajectory, mission)
    if a is None:
        return []
    lead = mission.leader_index
    return [trajectory.vehicle_ids[i] for i in np.flatnonzero(a.obstructed) if i != lead]


def obstructed_details(
    a: Arrival | None, trajectory: Trajectory, mission: Mission
) -> list[dict[str, Any]]:
    """Each goal that ended obstructed: who, the residual, the allowance and why."""
    if a is None:
        return []
    lead = mission.leader_index
    out = []
    for i in np.flatnonzero(a.obstructed):
        what = "target" if i == lead else "slot"
        out.append(
            {
                "vehicle": trajectory.vehicle_ids[i],
                "goal": what,
                "residual_m": float(a.residual_m[i]),
                "allowed_m": float(a.allowed_m[i]),
                "goal_clearance_m": float(a.goal_clearance_m[i]),
                "reachable_point_m": [float(x) for x in a.reachable_m[i]],
                "why": (
                    f"the {what} is {a.goal_clearance_m[i]:.2f} m from an obstacle surface, where "
                    "its repulsion outweighs the attraction within the tolerance; the vehicle "
                    f"is no farther from the {what} than its nearest reachable point, "
                    f"{a.allowed_m[i]:.2f} m away"
                ),
            }
        )
    return out


#: the height above the ground from which a vehicle's true position counts [m]
TRUTH_AIRBORNE_M = 0.5


def truth_summary(mission: Mission, path: Path) -> dict[str, Any]:
    """summary.json's ``truth`` from a ``--truth-out`` file: separation, clearance and contacts
    of the true positions over the whole run, boot to exit (every other key is computed on
    the autopilots' estimates); {} without a readable file for this mission's vehicles."""
    if not path.exists():
        return {}
    try:
        with np.load(path) as z:
            t, lat, lon, alt = z["t_s"], z["lat_deg"], z["lon_deg"], z["alt_m"]
    except (OSError, ValueError, KeyError) as exc:
        log.warning("%s: unreadable (%s)", path, exc)
        return {}
    if t.size == 0 or lat.ndim != 2 or lat.shape[1] != len(mission.vehicles):
        return {}
    o = mission.origin
    e, n, u = pymap3d.geodetic2enu(lat, lon, alt, o.lat_deg, o.lon_deg, o.alt_m)
    q = np.stack([e, n, u], axis=-1)
    # a vehicle on the ground (below TRUTH_AIRBORNE_M of the mission frame's ground) is no
    # data, as an absent one: a ball reaching down to a start is not a contact before take-off
    q[u < TRUTH_AIRBORNE_M] = np.nan
    truth = true_safety(q, scene_from_mission(mission))
    truth.update(samples=int(t.size), from_s=float(t[0]), to_s=float(t[-1]))
    return {"truth": truth}


def build_summary(
    mission: Mission,
    trajectory: Trajectory,
    *,
    wall_time_s: float,
    arrived: ArrivedFn | None = arrived_on_samples,
    **extra: Any,
) -> dict[str, Any]:
    """The summary dict of ``write_report`` without writing anything.

    ``extra`` keys are added to the summary and win over computed ones: a producer that has its
    own verdict passes ``reached=`` and ``time_to_goal_s=`` (the simulator's SimResult does).
    """
    scene = scene_from_mission(mission)
    mask = None
    if "reached" not in extra and arrived is not None:
        mask = arrived(trajectory, mission)
    metrics = compute_summary(trajectory, scene, arrived=mask, window_s=mission.tolerances.settle_s)
    summary: dict[str, Any] = {
        "summary_version": SUMMARY_VERSION,
        "mission": mission.name,
        "escape_method": mission.escape.method,
    }
    summary.update(metrics)
    final = _final_arrival(trajectory, mission)
    summary["obstructed_slots"] = [
        d["vehicle"] for d in obstructed_details(final, trajectory, mission) if d["goal"] == "slot"
    ]
    summary["obstructed"] = obstructed_details(final, trajectory, mission)
    summary["wall_time_s"] = float(wall_time_s)
    sim = summary["sim_time_s"]
    summary["realtime_factor"] = sim / wall_time_s if wall_time_s > 0 else None
    summary.update(extra)
    summary.setdefault("reached", False)
    summary.setdefault("time_to_goal_s", None)
    # strict: reached, and with no obstructed allowance: at the last sample (the simulator
    # stops at the arrival, which a slot's allowance may have carried for part of its window)
    # or over a whole settle window (the stack's logs go on after the arrival, through gusts).
    # A run that never arrived is not a strict success because its last sample was in place.
    in_place = final is not None and final.strict
    summary["strict_reached"] = bool(
        summary["reached"] and (in_place or bool(strict_on_samples(trajectory, mission).any()))
    )
    clean: dict[str, Any] = _jsonable(summary)
    return clean


def write_report(
    out_dir: Path,
    mission: Mission,
    trajectory: Trajectory,
    *,
    wall_time_s: float,
    plots: bool = True,
    arrived: ArrivedFn | None = arrived_on_samples,
    **extra: Any,
) -> dict[str, Any]:
    """Write summary.json, trajectory.npz, trajectory.csv and the plots into ``out_dir``.

    Returns the summary dict (what summary.json holds). See ``build_summary`` for ``extra``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = build_summary(mission, trajectory, wall_time_s=wall_time_s, arrived=arrived, **extra)
    files = ["summary.json", "trajectory.npz"]
    save_trajectory(
        out_dir / "trajectory.npz",
        trajectory,
        metadata={
            "mission": mission.name,
            "origin": mission.origin.model_dump(),
            "target_m": list(mission.target_m),
            "escape_method": mission.escape.method,
            "obstacles": [
                {"center_m": list(b.center_m), "radius_m": b.radius_m} for b in mission.balls
            ],
        },
    )
    if save_csv(out_dir / "trajectory.csv", trajectory):
        files.append("trajectory.csv")
    if plots and trajectory.n_samples > 0:
        title = _plot_title(summary)
        files += write_plots(
            out_dir,
            trajectory,
            scene_from_mission(mission),
            title=title,
            contacts=contact_points(trajectory, summary["collision_events"]),
        )
    summary["files"] = files
    for stale in REPORT_FILES - set(files):  # from an earlier run into the same folder
        (out_dir / stale).unlink(missing_ok=True)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def contact_points(
    trajectory: Trajectory, events: list[dict[str, Any]]
) -> list[tuple[float, float, float]]:
    """Where each listed collision event began: the vehicle's sampled position at its start."""
    ids = list(trajectory.vehicle_ids)
    out: list[tuple[float, float, float]] = []
    for e in events:
        i = ids.index(e["vehicle"])
        k = int(np.searchsorted(trajectory.t_s, e["start_s"] - 1e-9))
        k = min(k + 1, trajectory.n_samples - 1)  # the interval [k, k+1) was in contact
        q = trajectory.q_m[k, i]
        if np.all(np.isfinite(q)):
            out.append((float(q[0]), float(q[1]), float(q[2])))
    return out


def _plot_title(summary: dict[str, Any]) -> str:
    verdict = "reached" if summary["reached"] else "NOT reached"
    t = summary.get("time_to_goal_s")
    when = f" in {t:.1f} s" if isinstance(t, float) else ""
    return (
        f"{summary['mission']}  escape={summary['escape_method']}: {verdict}{when}, "
        f"collisions {summary['collisions']}"
    )


def _jsonable(value: Any) -> Any:
    """Plain JSON types: numpy scalars unwrapped, floats rounded, non-finite floats as null."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float):
        return float(f"{value:.{SIGNIFICANT_DIGITS}g}") if math.isfinite(value) else None
    return value
