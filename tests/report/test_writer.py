"""write_report on a hand-made trajectory and a real Mission: files, keys, verdict, stale files."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.mission import Mission, parse_mission
from companion.report.trajectory import Trajectory
from companion.report.writer import contact_points, write_report
from tests.report.synthetic import make_trajectory


def two_vehicle_mission() -> Mission:
    data: dict[str, Any] = {
        "schema_version": 1,
        "name": "unit_two",
        "origin": {"lat_deg": 47.0, "lon_deg": 8.0, "alt_m": 400.0},
        "vehicles": [
            {"id": "L", "start_m": [0.0, 0.0, 10.0]},
            {"id": "F1", "start_m": [-10.0, 0.0, 10.0]},
        ],
        "leader": "L",
        "target_m": [50.0, 0.0, 10.0],
        "formation": {"slots": [{"vehicle": "F1", "offset_m": [-10.0, 0.0, 0.0]}]},
        "obstacles": {"balls": [{"center_m": [25.0, 0.0, 30.0], "radius_m": 5.0}]},
        "limits": {"vehicle_radius_m": 0.5, "min_separation_m": 2.0},
        "tolerances": {
            "goal_radius_m": 1.0,
            "goal_speed_m_s": 0.5,
            "slot_tolerance_m": 0.5,
            "settle_s": 2.0,
        },
    }
    return parse_mission(data, source="unit")


def straight_flight(t_count: int = 61, climb_at: int | None = None) -> Trajectory:
    """Leader 0 -> 50 m east in 40 s then holds; F1 10 m behind; optional climb into the ball."""
    t = np.linspace(0.0, 60.0, t_count)
    x = np.minimum(t / 40.0, 1.0) * 50.0
    q = np.zeros((t_count, 2, 3))
    q[:, 0, 0] = x
    q[:, 1, 0] = x - 10.0
    q[:, :, 2] = 10.0
    if climb_at is not None:
        q[climb_at, 0] = [25.0, 0.0, 26.0]  # one sample inside the ball (top at 35, bottom 25)
    target = np.broadcast_to([50.0, 0.0, 10.0], (t_count, 3))
    slot = q[:, 0] - [10.0, 0.0, 0.0]
    return make_trajectory(q, t, goal_m=np.stack([target, slot], axis=1))


def test_write_report_files_and_verdict(tmp_path: Path) -> None:
    mission = two_vehicle_mission()
    tr = straight_flight()
    s = write_report(tmp_path, mission, tr, wall_time_s=0.5)
    assert s["reached"] is True  # arrived from t = 40 s (speed 0 after), held 20 s
    # at t = 40 s the (central-difference) speed is still 0.625 m/s: the first 2 s window
    # whose mean speed is within 0.5 m/s is 40-42 s, and the time to goal is when it began
    assert s["time_to_goal_s"] == pytest.approx(40.0)
    assert s["collisions"] == 0
    assert s["min_clearance_m"] == pytest.approx(20.0 - 5.0 - 0.5)
    assert s["realtime_factor"] == pytest.approx(120.0)
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk == s
    assert set(s["files"]) == {
        "summary.json",
        "trajectory.npz",
        "trajectory.csv",
        "trajectories_3d.png",
        "top_view.png",
        "side_view.png",
        "tracking_errors.png",
    }
    assert all((tmp_path / f).exists() for f in s["files"])


def test_extra_keys_win_and_stale_plots_go(tmp_path: Path) -> None:
    mission = two_vehicle_mission()
    tr = straight_flight()
    write_report(tmp_path, mission, tr, wall_time_s=1.0)
    (tmp_path / "escape.png").write_bytes(b"old")  # as if an earlier run had escapes
    s = write_report(
        tmp_path, mission, tr, wall_time_s=1.0, plots=False, reached=False, producer="unit"
    )
    assert s["reached"] is False and s["producer"] == "unit"
    assert not list(tmp_path.glob("*.png"))


def test_collision_is_counted_and_located(tmp_path: Path) -> None:
    mission = two_vehicle_mission()
    tr = straight_flight(climb_at=20)
    s = write_report(tmp_path, mission, tr, wall_time_s=1.0, plots=False)
    assert s["collisions"] == 1
    (event,) = s["collision_events"]
    assert event["vehicle"] == "L" and event["other"] == 0
    assert event["depth_m"] == pytest.approx(5.0 - 4.0 + 0.5)  # centre 4 m away, r 5, r_v 0.5
    (point,) = contact_points(tr, s["collision_events"])
    assert point == pytest.approx((25.0, 0.0, 26.0))


def test_every_summary_key_is_documented(tmp_path: Path) -> None:
    doc = (Path(__file__).resolve().parents[2] / "docs" / "simulate.md").read_text()
    section = doc.split("## summary.json", 1)[1].split("\n## ", 1)[0]
    documented: set[str] = set()
    for line in section.splitlines():
        if line.startswith("| `"):
            first_cell = line.split("|")[1]
            documented |= {part.strip("` ") for part in first_cell.split(",")}
    s = write_report(tmp_path, two_vehicle_mission(), straight_flight(), wall_time_s=1.0)
    # added by `iapf simulate` from SimResult
    simulator_only = {"stop_reason", "sim_steps", "assembly_s", "min_separation_all_phases_m",
                      "collisions_all_phases"}  # fmt: skip
    assert set(s) - documented == set()
    assert documented - set(s) == simulator_only
