"""The mission's geofence as each autopilot's own fence: the parameters, and their upload.

The mission's fence is a box in the mission frame; the companion clamps its setpoints to it.
The autopilot is the backstop for when the companion does not (a crash, a bug, a lost link):
both autopilots' parameter fences are a cylinder around home, so each vehicle gets the
cylinder around its start that holds the whole box (the farthest box corner, plus the
mission's ``tolerances.start_m`` by which home may differ from start_m), up to the box's top.
A vehicle inside the box is always inside its fence; one that leaves the fence has left the
box too. Polygon fences (the mission protocol's fence items) are not uploaded.

- ArduCopter: FENCE_TYPE = 3 (max altitude 1 + circle 2), FENCE_RADIUS, FENCE_ALT_MAX (above
  home [m]), FENCE_ACTION (0 report, 1 RTL or land, 2 land, 4 brake or land), FENCE_ENABLE 1.
- PX4: GF_MAX_HOR_DIST, GF_MAX_VER_DIST (from home [m]), GF_ACTION (1 warning, 2 hold,
  3 return, 5 land).
"""

from __future__ import annotations

import logging
import math

from companion.mavlink.api import VehicleLink
from companion.mavlink.param_journal import ParamJournal
from companion.mission.schema import Geofence

log = logging.getLogger(__name__)

ACTIONS: dict[str, dict[str, float]] = {
    "ardupilot": {"report": 0, "rtl": 1, "land": 2, "hold": 4},
    "px4": {"report": 1, "hold": 2, "rtl": 3, "land": 5},
}


def fence_params(
    flavour: str, fence: Geofence, home_enu_m: tuple[float, float, float], home_slack_m: float
) -> dict[str, float]:
    """The parameters, in the order to write them (the enable last), for a vehicle whose
    home is ``home_enu_m`` (mission frame [m]) give or take ``home_slack_m``."""
    hx, hy, hz = home_enu_m
    (x0, y0, _), (x1, y1, z1) = fence.min_m, fence.max_m
    corners = ((x0, y0), (x0, y1), (x1, y0), (x1, y1))
    radius = max(math.hypot(x - hx, y - hy) for x, y in corners) + home_slack_m
    alt_max = z1 - hz + home_slack_m
    radius, alt_max = math.ceil(radius), math.ceil(alt_max)  # whole metres, never inside
    action = ACTIONS[flavour][fence.breach_action]
    if flavour == "ardupilot":
        return {
            "FENCE_TYPE": 3.0,
            "FENCE_RADIUS": float(radius),
            "FENCE_ALT_MAX": float(alt_max),
            "FENCE_ACTION": action,
            "FENCE_ENABLE": 1.0,
        }
    return {"GF_MAX_HOR_DIST": float(radius), "GF_MAX_VER_DIST": float(alt_max),
            "GF_ACTION": action}  # fmt: skip


async def upload_fence(
    link: VehicleLink,
    fence: Geofence,
    home_enu_m: tuple[float, float, float],
    home_slack_m: float,
    journal: ParamJournal,
) -> dict[str, float]:
    """Write the fence parameters (each through ``journal``, so it is restored at the end);
    returns what was written. Raises CommandRejected / WaitTimeout as ``set_param``."""
    params = fence_params(link.flavour.name, fence, home_enu_m, home_slack_m)
    for name, value in params.items():
        await journal.set(link, name, value)
    log.info("%s: geofence uploaded: %s", link.peer, params)
    return params
