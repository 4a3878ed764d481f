"""The swarm's own arrival verdict, read back from its companions' logs.

On the stack the companions decide arrival, on their own view of the swarm (each neighbour a
message old), and act on it: the leader holds or lands, every vehicle ends its mission. The
report's ``reached`` and ``time_to_goal_s`` are that decision, so the merged report and the
companions can never disagree. The same arrival rule evaluated on the merged, time-aligned
logs is kept beside it (``arrival_on_logs``): the two views differ by centimetres, and on PX4,
whose estimate wanders about as far as the slot tolerance, a streak the logs show may not be
one a companion saw (or the reverse).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from companion.fly.log import load_samples
from companion.fly.merge import go_time, phase_time
from companion.mission import Mission
from companion.report.metrics import first_arrival
from companion.report.trajectory import Trajectory


def swarm_verdict(
    mission: Mission, vehicle_dirs: dict[str, Path], trajectory: Trajectory
) -> dict[str, Any]:
    """``reached``: the leader's companion entered the arrived phase (its arrival rule held
    for ``tolerances.settle_s``); ``time_to_goal_s``: when that streak began, from the go;
    ``arrival_on_logs``: the same rule on the merged logs (``reached``, ``time_to_goal_s``)."""
    from companion.report.writer import arrived_on_samples

    lead = load_samples(vehicle_dirs[mission.vehicle_ids[mission.leader_index]])
    t_go = None if lead is None or lead["t_s"].size == 0 else go_time(lead)
    t_arrived = None if lead is None or t_go is None else phase_time(lead, "arrived")
    settle = float(mission.tolerances.settle_s)
    ttg = None if t_arrived is None or t_go is None else max(0.0, t_arrived - settle - t_go)
    on_logs = first_arrival(trajectory.t_s, arrived_on_samples(trajectory, mission), settle)
    return {
        "reached": t_arrived is not None,
        "time_to_goal_s": ttg,
        "arrival_on_logs": {"reached": on_logs is not None, "time_to_goal_s": on_logs},
    }
