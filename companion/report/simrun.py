"""Run the ideal-model simulator and turn its SimResult into what write_report takes."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Any, Literal

from companion.core.simulator import ProgressFn, SimResult, simulate
from companion.mission.schema import Mission
from companion.report.trajectory import Trajectory


@dataclass(frozen=True, slots=True)
class SimRun:
    """A finished simulation: its trajectory (with the exact minima), verdict and wall time."""

    mission: Mission
    result: SimResult
    trajectory: Trajectory
    wall_time_s: float

    def report_fields(self) -> dict[str, Any]:
        """The simulator's own verdict and counters, as extra summary keys."""
        r = self.result
        return {
            "reached": bool(r.reached),
            "time_to_goal_s": None if r.time_to_goal_s is None else float(r.time_to_goal_s),
            "stop_reason": r.stop_reason,
            "sim_steps": int(r.steps),
            # as the stack's summary: the assembly before the go is not in the trajectory
            "assembly_s": float(r.assembly.duration_s),
            "min_separation_all_phases_m": _finite(
                min(r.assembly.min_separation_m, r.min_separation_m)
            ),
            "collisions_all_phases": int(r.assembly.contacts + r.contacts),
        }


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def run_simulation(
    mission: Mission,
    escape: Literal["none", "rotating"] | None = None,
    progress: ProgressFn | None = None,
) -> SimRun:
    """Simulate ``mission`` (escape from the file unless given) and time it on the wall clock;
    ``progress`` sees every sample (companion.core.simulator.simulate)."""
    if escape is not None:
        mission = mission.with_escape(escape)
    started = time.perf_counter()
    result = simulate(mission, progress=progress)
    wall = time.perf_counter() - started
    # The simulator tracks minima at every integration step, finer than it samples. Its
    # separation covers graph neighbours and every pair within the avoidance scan: each value
    # is a distance that occurred, so the minimum with the sampled all-pairs scan is right.
    exact_sep = _finite(result.min_separation_m)
    trajectory = replace(
        result.trajectory,
        exact_min_clearance_m=_finite(result.min_clearance_m),
        exact_min_separation_m=exact_sep,
    )
    return SimRun(mission=mission, result=result, trajectory=trajectory, wall_time_s=wall)
