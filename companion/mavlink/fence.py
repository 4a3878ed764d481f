"""The mission's geofence as each autopilot's own fence: the parameters, and their upload.

The mission's fence is a box in the mission frame; the companion clamps its setpoints to it.
The autopilot is the backstop for when the companion does not (a crash, a bug, a lost link):
both autopilots' parameter fences are a cylinder around home, so each vehicle gets the
cylinder around its start that holds the whole box (the farthest box corner, plus the
mission's ``tolerances.start_m`` by which home may differ from start_m), up to the box's top.
A vehicle inside the box is always inside its fence; one that leaves the fence has left the
box too.

The box's own outline goes up too, as an inclusion polygon over the mission protocol (fence
items, mission_type MAV_MISSION_TYPE_FENCE: four MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
items, param1 = 4, the box's corners on the ground converted from the mission frame to WGS-84
with pymap3d). The polygon is the box's sides; the cylinder stays as the outer backstop and
the altitude stays in the parameters. It is only uploaded to an autopilot that holds no fence
items (read first with MISSION_REQUEST_LIST): one that has some keeps them, with a warning,
and gets the cylinder only. What went up is read back (the download of the same protocol) and
compared vertex by vertex, to the 1e-7 degree MISSION_ITEM_INT carries: an autopilot holding
other items than it acknowledged has them cleared again and gets the cylinder only; one whose
download fails keeps the polygon, said unverified. The items uploaded are cleared (MISSION_CLEAR_ALL, FENCE) at the
end by the parameter journal, before the parameters are put back. The MAVSDK link does the
same through MAVSDK's geofence plugin (download, upload, clear: MavsdkFence).

- ArduCopter: FENCE_TYPE = 3 (max altitude 1 + circle 2), 7 with the polygon (+ 4),
  FENCE_RADIUS, FENCE_ALT_MAX (above home [m]), FENCE_ACTION (0 report, 1 RTL or land,
  2 land, 4 brake or land), FENCE_ENABLE 1.
- PX4: GF_MAX_HOR_DIST, GF_MAX_VER_DIST (from home [m]), GF_ACTION (1 warning, 2 hold,
  3 return, 5 land), the action of the uploaded polygon too.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import pymap3d
from pymavlink.dialects.v20 import common as mavlink

from companion.errors import CommandRejected, WaitTimeout
from companion.mavlink.api import VehicleLink
from companion.mavlink.mission_protocol import FENCE, MissionItem
from companion.mavlink.param_journal import ParamJournal
from companion.mission.schema import Geofence, Origin

log = logging.getLogger(__name__)

ACTIONS: dict[str, dict[str, float]] = {
    "ardupilot": {"report": 0, "rtl": 1, "land": 2, "hold": 4},
    "px4": {"report": 1, "hold": 2, "rtl": 3, "land": 5},
}


def box_corners_deg(fence: Geofence, origin: Origin) -> list[tuple[float, float]]:
    """The box's four corners on the ground as (latitude, longitude) [deg], WGS-84, counter-
    clockwise from (min x, min y) (the mission frame is ENU at ``origin``)."""
    (x0, y0, _), (x1, y1, _) = fence.min_m, fence.max_m
    out = []
    for e, n in ((x0, y0), (x1, y0), (x1, y1), (x0, y1)):
        lat, lon, _ = pymap3d.enu2geodetic(e, n, 0.0, origin.lat_deg, origin.lon_deg,
                                           origin.alt_m)  # fmt: skip
        out.append((float(lat), float(lon)))
    return out


def polygon_items(corners_deg: list[tuple[float, float]]) -> list[MissionItem]:
    """One inclusion polygon: a FENCE_POLYGON_VERTEX_INCLUSION item per vertex, param1 the
    vertex count, frame GLOBAL (x/y latitude/longitude degE7 in MISSION_ITEM_INT)."""
    n = float(len(corners_deg))
    return [
        MissionItem(
            mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
            mavlink.MAV_FRAME_GLOBAL,
            (n, 0.0, 0.0, 0.0),
            lat,
            lon,
        )  # fmt: skip
        for lat, lon in corners_deg
    ]


def same_polygon(items: list[MissionItem], corners_deg: list[tuple[float, float]]) -> bool:
    """``items`` are the inclusion polygon of ``corners_deg`` (to MISSION_ITEM_INT's degE7)."""
    if len(items) != len(corners_deg):
        return False
    return all(
        it.command == mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
        and round(it.params[0]) == len(corners_deg)
        and round(it.x_deg * 1e7) == round(lat * 1e7)
        and round(it.y_deg * 1e7) == round(lon * 1e7)
        for it, (lat, lon) in zip(items, corners_deg, strict=True)
    )


def fence_params(
    flavour: str,
    fence: Geofence,
    home_enu_m: tuple[float, float, float],
    home_slack_m: float,
    polygon: bool = False,
) -> dict[str, float]:
    """The parameters, in the order to write them (the enable last), for a vehicle whose
    home is ``home_enu_m`` (mission frame [m]) give or take ``home_slack_m``; ``polygon``:
    the box's polygon is on the autopilot too (ArduCopter's FENCE_TYPE has it)."""
    hx, hy, hz = home_enu_m
    (x0, y0, _), (x1, y1, z1) = fence.min_m, fence.max_m
    corners = ((x0, y0), (x0, y1), (x1, y0), (x1, y1))
    radius = max(math.hypot(x - hx, y - hy) for x, y in corners) + home_slack_m
    alt_max = z1 - hz + home_slack_m
    radius, alt_max = math.ceil(radius), math.ceil(alt_max)  # whole metres, never inside
    action = ACTIONS[flavour][fence.breach_action]
    if flavour == "ardupilot":
        return {
            "FENCE_TYPE": 7.0 if polygon else 3.0,
            "FENCE_RADIUS": float(radius),
            "FENCE_ALT_MAX": float(alt_max),
            "FENCE_ACTION": action,
            "FENCE_ENABLE": 1.0,
        }
    return {"GF_MAX_HOR_DIST": float(radius), "GF_MAX_VER_DIST": float(alt_max),
            "GF_ACTION": action}  # fmt: skip


@dataclass(frozen=True, slots=True)
class FenceUpload:
    """What went up: the parameters written, the polygon's corners [deg] (empty: none), why
    there is no polygon ("" when there is one, or none was asked for), and whether the
    polygon was read back from the autopilot as sent (False: not read back, see the log)."""

    params: dict[str, float]
    polygon_deg: list[tuple[float, float]] = field(default_factory=list)
    no_polygon: str = ""
    verified: bool = False


async def upload_fence(
    link: VehicleLink,
    fence: Geofence,
    home_enu_m: tuple[float, float, float],
    home_slack_m: float,
    journal: ParamJournal,
    origin: Origin | None = None,
) -> FenceUpload:
    """With ``origin`` (the mission's), the box's polygon (see the module's docstring; a
    refusal or silence is logged and leaves the cylinder only); then the fence parameters,
    each through ``journal``, so it is restored at the end. Raises CommandRejected /
    WaitTimeout as ``set_param``."""
    corners: list[tuple[float, float]] = []
    why, verified = "", False
    if origin is not None:
        corners, why, verified = await _upload_polygon(
            link, box_corners_deg(fence, origin), journal
        )
    params = fence_params(link.flavour.name, fence, home_enu_m, home_slack_m, bool(corners))
    for name, value in params.items():
        await journal.set(link, name, value)
    polygon = f"polygon {corners}" if corners else f"no polygon: {why}" if why else "no polygon"
    log.info("%s: geofence uploaded: %s, %s", link.peer, params, polygon)
    return FenceUpload(params, corners, why, verified)


async def clear_fence_items(link: VehicleLink) -> None:
    """MISSION_CLEAR_ALL of the fence items (the journal's undo of an upload)."""
    channel = link.mission_protocol()
    if channel is not None:
        await channel.clear(FENCE)


async def _upload_polygon(
    link: VehicleLink, corners: list[tuple[float, float]], journal: ParamJournal
) -> tuple[list[tuple[float, float]], str, bool]:
    """The corners uploaded (and their clearing journalled), or none and why not; and whether
    they were read back as sent."""
    channel = link.mission_protocol()
    if channel is None:
        why = "this link has no mission protocol"
        log.warning("%s: geofence polygon not uploaded: %s; the cylinder only", link.peer, why)
        return [], why, False
    try:
        held = await channel.count(FENCE)
        if held:
            why = f"the autopilot already holds {held} fence items (kept, not overwritten)"
            log.warning("%s: geofence polygon not uploaded: %s; the cylinder only",
                        link.peer, why)  # fmt: skip
            return [], why, False
        journal.undo("fence items", clear_fence_items)
        await channel.upload(FENCE, polygon_items(corners))
    except (CommandRejected, WaitTimeout) as exc:
        log.error("%s: geofence polygon not uploaded: %s; the cylinder only", link.peer, exc)
        return [], str(exc), False
    try:
        back = await channel.download(FENCE)
    except (CommandRejected, WaitTimeout) as exc:
        log.warning("%s: geofence polygon uploaded but not read back: %s", link.peer, exc)
        return corners, "", False
    if not same_polygon(back, corners):
        why = f"read back differently ({len(back)} items for the {len(corners)} vertices sent)"
        log.error("%s: geofence polygon %s; cleared, the cylinder only", link.peer, why)
        try:
            await channel.clear(FENCE)
        except (CommandRejected, WaitTimeout) as exc:
            log.error("%s: the fence items read back wrong could not be cleared: %s",
                      link.peer, exc)  # fmt: skip
        return [], why, False
    return corners, "", True
