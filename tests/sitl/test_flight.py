"""`iapf run --sim arducopter|px4`: three real autopilots fly a short formation mission."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from tests.sitl.conftest import ROOT, processes_under, simulator_failure

pytestmark = pytest.mark.sitl

# Leader and two followers in a V, 30 m to the target, nothing in the way.
SHORT = """\
schema_version: 1
name: sitl_short
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
vehicles:
  - {id: L,  start_m: [0.0, 0.0, 10.0]}
  - {id: F1, start_m: [-5.196152, -3.0, 10.0]}
  - {id: F2, start_m: [-5.196152, 3.0, 10.0]}
leader: L
target_m: [30.0, 0.0, 10.0]
formation:
  heading: start_to_target
  slots:
    - {vehicle: F1, distance_m: 6.0, bearing_deg: 30.0}
    - {vehicle: F2, distance_m: 6.0, bearing_deg: -30.0}
limits:
  v_max_m_s: 3.0
  a_max_m_s2: 2.0
  climb_m_s: 2.0
  descent_m_s: 1.5
  min_separation_m: 2.0
  vehicle_radius_m: 0.5
  geofence: {min_m: [-30.0, -30.0, 2.0], max_m: [70.0, 30.0, 30.0]}
sim: {t_max_s: 90.0}
"""


MIN_SEPARATION_M = 2.0  # = limits.min_separation_m above


def fly_and_check(sim: str, tmp_path: Path, base: int) -> None:
    """Fly SHORT and check it; once more if the firmware's own simulator failed (its
    sensors stopped: conftest.simulator_failure), which says nothing about the companions."""
    try:
        fly_once(sim, tmp_path / "first", base)
    except AssertionError:
        why = simulator_failure(tmp_path / "first" / "run")
        if why is None:
            raise
        print(f"the firmware's simulator failed ({why}); flying once more")
        fly_once(sim, tmp_path / "again", base)


def fly_once(sim: str, tmp_path: Path, base: int) -> None:
    tmp_path.mkdir(parents=True)
    mission = tmp_path / "short.yaml"
    mission.write_text(SHORT)
    out = tmp_path / "run"
    proc = subprocess.run(
        [
            sys.executable, "-m", "companion", "run", str(mission), "--sim", sim,
            "--sitl-instance-base", str(base), "--out", str(out), "--no-plots",
            "--timeout", "200",
        ],
        capture_output=True, text=True, cwd=ROOT, timeout=280,
    )  # fmt: skip
    assert processes_under(tmp_path) == [], "SITL processes left behind"
    path = out / "summary.json"
    s: dict[str, Any] = json.loads(path.read_text()) if path.exists() else {}
    problems = []
    if proc.returncode != 0:
        problems.append(f"exit status {proc.returncode}")
    if not s:
        problems.append("no summary.json")
    else:
        assert s["sim"] == sim
        if s["reached"] is not True:
            problems.append(f"not reached (final distance {s['final_distance_to_target_m']} m)")
        if s["collisions"] != 0:
            problems.append(f"{s['collisions']} collisions: {s['collision_events']}")
        if s["min_separation_m"] is None or s["min_separation_m"] < MIN_SEPARATION_M:
            problems.append(f"min separation {s['min_separation_m']} m")
        if s.get("collisions_all_phases") != 0:
            problems.append(f"{s.get('collisions_all_phases')} collisions before go")
        # 1 s after the arrival verdict (within 0.5 m), on two estimates that wander (EKF2)
        if s["final_tracking_error_m"] is None or s["final_tracking_error_m"] >= 2 * 0.5:
            problems.append(f"final tracking error {s['final_tracking_error_m']} m")
    problems += fence_problems(out)
    log = proc.stdout[-3000:] + proc.stderr[-2000:]
    assert not problems, "; ".join(problems) + "\n" + log


def fence_problems(out: Path) -> list[str]:
    """Each companion put the mission's box on its autopilot as a polygon and read it back."""
    problems = []
    for events in sorted((out / "vehicles").glob("*/events.jsonl")):
        fence = [e for e in map(json.loads, events.read_text().splitlines())
                 if e.get("event") == "fence"]  # fmt: skip
        vid = events.parent.name
        if not fence:
            problems.append(f"{vid}: no fence uploaded")
        elif len(fence[0]["polygon"]) != 4 or not fence[0]["verified"]:
            problems.append(f"{vid}: fence polygon {fence[0]['polygon']} "
                            f"verified {fence[0]['verified']}: {fence[0]['no_polygon']}")  # fmt: skip
    return problems


@pytest.mark.timeout(480)  # a second flight when the simulator failed (fly_and_check)
def test_arducopter_flies_three_vehicles_to_the_target(arducopter: object, tmp_path: Path) -> None:
    fly_and_check("arducopter", tmp_path, base=3)


@pytest.mark.timeout(480)  # a second flight when the simulator failed (fly_and_check)
def test_px4_flies_three_vehicles_to_the_target(px4: object, tmp_path: Path) -> None:
    fly_and_check("px4", tmp_path, base=3)
