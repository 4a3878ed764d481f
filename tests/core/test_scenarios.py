"""Beyond the paper's files: a concave trap and a gap narrower than the formation.

Plain APF stalls in both; the rotating field must get the six-UAV formation through without
contact. (Regression tests for the detector's release/axis/stuck-leader rules.)
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from companion.core.simulator import SimResult, simulate
from companion.mission import parse_mission

BASE = Path(__file__).resolve().parents[2] / "missions" / "paper_local_minimum.yaml"


def _cup() -> list[dict[str, Any]]:
    """15 balls of radius 7 on a spherical cap of radius 22 around (80, 0, 30), open to -x."""
    balls = []
    for th in np.radians([-60, -30, 0, 30, 60]):
        for ph in np.radians([-40, 0, 40]):
            c = [
                80 + 22 * np.cos(th) * np.cos(ph),
                22 * np.sin(th) * np.cos(ph),
                30 + 22 * np.sin(ph),
            ]
            balls.append({"center_m": [float(x) for x in c], "radius_m": 7.0})
    return balls


SCENARIOS = {
    "concave_cup": _cup(),
    # two balls leaving a 12 m gap on the line; the formation is 20 m wide
    "narrow_gap": [
        {"center_m": [80.0, 16.0, 30.0], "radius_m": 10.0},
        {"center_m": [80.0, -16.0, 30.0], "radius_m": 10.0},
    ],
}


@pytest.fixture(scope="module")
def runs() -> dict[tuple[str, str], SimResult]:
    base = yaml.safe_load(BASE.read_text())
    out = {}
    for name, balls in SCENARIOS.items():
        d = copy.deepcopy(base)
        d["name"] = name
        d["obstacles"] = {"balls": balls}
        d["sim"] = {"dt_s": 0.025, "t_max_s": 180.0}
        m = parse_mission(d, source=name)
        for method in ("none", "rotating"):
            out[(name, method)] = simulate(m, escape=method)
    return out


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_plain_apf_stalls(runs: dict[tuple[str, str], SimResult], name: str) -> None:
    r = runs[(name, "none")]
    assert not r.reached and r.stop_reason == "stalled"


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_rotating_field_gets_through(runs: dict[tuple[str, str], SimResult], name: str) -> None:
    r = runs[(name, "rotating")]
    assert r.reached and r.min_clearance_m > 0.0
    assert r.min_separation_m > 2.0
    assert np.nanmax(r.trajectory.tracking_error_m[-1]) < 0.5
