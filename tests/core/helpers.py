"""Small builders for core tests: missions from dicts, control params, numeric gradients."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from companion.core import control_params
from companion.core.types import ControlParams, FloatArray
from companion.mission import Mission, parse_mission


def mission_dict(**overrides: Any) -> dict[str, Any]:
    """A valid six-UAV mission as a plain dict (paper formation, one ball on the line)."""
    d: dict[str, Any] = {
        "schema_version": 1,
        "name": "t",
        "origin": {"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488.0},
        "vehicles": [
            {"id": "L", "start_m": [0.0, 0.0, 30.0]},
            {"id": "F1", "start_m": [-8.660254, -5.0, 30.0]},
            {"id": "F2", "start_m": [-8.660254, 5.0, 30.0]},
        ],
        "leader": "L",
        "target_m": [100.0, 0.0, 30.0],
        "formation": {
            "slots": [
                {"vehicle": "F1", "distance_m": 10.0, "bearing_deg": 30.0},
                {"vehicle": "F2", "distance_m": 10.0, "bearing_deg": -30.0},
            ]
        },
        "obstacles": {"balls": [{"center_m": [50.0, 0.0, 30.0], "radius_m": 8.0}]},
        # the paper's IAPF, the rotating field alone: the law's tests fly it unguided
        "escape": {"method": "rotating", "guide": False},
    }
    d.update(overrides)
    return d


def make_mission(**overrides: Any) -> Mission:
    return parse_mission(mission_dict(**overrides), source="<test>")


def make_params(**overrides: Any) -> ControlParams:
    return control_params(make_mission(**overrides))


def num_grad(f: Callable[[FloatArray], float], x: FloatArray, h: float = 1e-6) -> FloatArray:
    """Central-difference gradient of a scalar function of a flat or (N, 3) array."""
    g = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        xp, xm = x.copy(), x.copy()
        xp[idx] += h
        xm[idx] -= h
        g[idx] = (f(xp) - f(xm)) / (2 * h)
    return g
