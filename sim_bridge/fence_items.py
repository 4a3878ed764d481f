"""The fence items of one emulated autopilot over the MAVLink mission protocol, mission_type
MAV_MISSION_TYPE_FENCE (pure: messages in, replies out), as PX4 and ArduCopter take them.

Upload: MISSION_COUNT -> MISSION_REQUEST_INT for each item in turn -> MISSION_ACK. The
emulator has no timers of its own: a repeated MISSION_COUNT starts over, a repeated item is
answered with the request for the next one again, and a repeated last item after the upload
ended with its MISSION_ACK again (the sender's retries drive a lost message). Download:
MISSION_REQUEST_LIST -> MISSION_COUNT, MISSION_REQUEST_INT (legacy MISSION_REQUEST) -> the
item as MISSION_ITEM_INT (MISSION_ITEM). MISSION_CLEAR_ALL (FENCE or ALL) removes them.

Taken: one inclusion polygon, MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION items in a global
frame, each with param1 = the vertex count (3 to ``MAX_VERTICES``). Anything else (exclusion
polygons, circles, several polygons) is refused with MAV_MISSION_UNSUPPORTED or the failing
field's MAV_MISSION_INVALID_*, and the items held before stay.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav

from .physics import F64

log = logging.getLogger(__name__)

FENCE = mav.MAV_MISSION_TYPE_FENCE
MAX_VERTICES = 64
_GLOBAL_FRAMES = frozenset({mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT,
                            mav.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                            mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT})  # fmt: skip

#: (latitude, longitude) [deg] -> (north, east) in the vehicle's local frame [m]
ToNorthEast = Callable[[float, float], tuple[float, float]]


class FenceItems:
    """The fence items of one vehicle and the transfer in progress; ``polygon_ne`` is what
    the vehicle enforces: (K, 2) local (north, east) of the vertices [m], None without one."""

    def __init__(self, index: int, to_ne: ToNorthEast) -> None:
        self.index = index
        self._to_ne = to_ne
        self.items: list[Any] = []  # the MISSION_ITEM_INTs taken
        self.polygon_ne: F64 | None = None
        self._rx: list[Any] | None = None  # an upload in progress: the items so far
        self._rx_count = 0
        self._acked_count = 0  # the last upload's count (a repeat of its last item: ACK again)

    # ------------------------------------------------------------------- upload
    def on_count(self, msg: Any) -> list[Any]:
        n = int(msg.count)
        if n == 0:
            self._rx = None
            self._store([])
            return [self._ack(msg, mav.MAV_MISSION_ACCEPTED)]
        if n > MAX_VERTICES:
            self._rx = None
            return [self._ack(msg, mav.MAV_MISSION_NO_SPACE)]
        self._rx, self._rx_count = [], n
        return [self._request(msg, 0)]

    def on_item(self, msg: Any) -> list[Any]:
        seq = int(msg.seq)
        if self._rx is None:
            if self._acked_count and seq == self._acked_count - 1:
                return [self._ack(msg, mav.MAV_MISSION_ACCEPTED)]  # our ACK was lost
            return []  # no upload running: nothing asked for this item
        if seq != len(self._rx):  # a repeat (our request was lost) or out of turn
            return [self._request(msg, len(self._rx))]
        problem = self._check_item(msg)
        if problem:
            self._rx = None
            return [self._ack(msg, problem)]
        self._rx.append(msg)
        if len(self._rx) < self._rx_count:
            return [self._request(msg, len(self._rx))]
        items, self._rx = self._rx, None
        if any(int(it.param1) != len(items) for it in items) or len(items) < 3:
            log.warning("vehicle %d: fence refused: not one polygon of param1 = %d vertices",
                        self.index, len(items))  # fmt: skip
            return [self._ack(msg, mav.MAV_MISSION_INVALID_PARAM1)]
        self._store(items)
        return [self._ack(msg, mav.MAV_MISSION_ACCEPTED)]

    def _check_item(self, msg: Any) -> int:
        """0 for an item this autopilot takes, else the MAV_MISSION_RESULT refusing it."""
        if int(msg.command) != mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION:
            return int(mav.MAV_MISSION_UNSUPPORTED)
        if int(msg.frame) not in _GLOBAL_FRAMES:
            return int(mav.MAV_MISSION_UNSUPPORTED_FRAME)
        lat, lon = msg.x / 1e7, msg.y / 1e7
        if not -90.0 <= lat <= 90.0:
            return int(mav.MAV_MISSION_INVALID_PARAM5_X)
        if not -180.0 <= lon <= 180.0:
            return int(mav.MAV_MISSION_INVALID_PARAM6_Y)
        return 0

    def _store(self, items: list[Any]) -> None:
        self.items = items
        self._acked_count = len(items)
        if not items:
            self.polygon_ne = None
            return
        ne = [self._to_ne(it.x / 1e7, it.y / 1e7) for it in items]
        self.polygon_ne = np.array(ne, dtype=np.float64)
        log.info("vehicle %d: fence polygon of %d vertices", self.index, len(items))

    # ----------------------------------------------------------------- download
    def on_request_list(self, msg: Any) -> list[Any]:
        return [mav.MAVLink_mission_count_message(
            msg.get_srcSystem(), msg.get_srcComponent(), len(self.items), FENCE)]  # fmt: skip

    def on_request(self, msg: Any, legacy: bool) -> list[Any]:
        seq = int(msg.seq)
        if not 0 <= seq < len(self.items):
            return [self._ack(msg, mav.MAV_MISSION_INVALID_SEQUENCE)]
        it = self.items[seq]
        to = (msg.get_srcSystem(), msg.get_srcComponent())
        if legacy:
            return [mav.MAVLink_mission_item_message(
                *to, seq, it.frame, it.command, 0, 1, it.param1, it.param2, it.param3,
                it.param4, it.x / 1e7, it.y / 1e7, it.z, FENCE)]  # fmt: skip
        return [mav.MAVLink_mission_item_int_message(
            *to, seq, it.frame, it.command, 0, 1, it.param1, it.param2, it.param3, it.param4,
            it.x, it.y, it.z, FENCE)]  # fmt: skip

    # -------------------------------------------------------------------- clear
    def on_clear(self, msg: Any) -> list[Any]:
        self._rx = None
        self._store([])
        return [self._ack(msg, mav.MAV_MISSION_ACCEPTED)]

    # ------------------------------------------------------------------ replies
    def _ack(self, msg: Any, result: int) -> Any:
        return mav.MAVLink_mission_ack_message(
            msg.get_srcSystem(), msg.get_srcComponent(), result, FENCE
        )

    def _request(self, msg: Any, seq: int) -> Any:
        return mav.MAVLink_mission_request_int_message(
            msg.get_srcSystem(), msg.get_srcComponent(), seq, FENCE
        )


def inside_polygon(poly_ne: F64, north: float, east: float) -> bool:
    """Whether (north, east) lies inside the polygon (K, 2) of (north, east) vertices [m]
    (even-odd ray casting; a point on an edge may fall either way)."""
    inside = False
    pts = poly_ne.tolist()  # Python floats: the loop runs per vehicle per physics step
    k = len(pts)
    for a in range(k):
        (n0, e0), (n1, e1) = pts[a], pts[(a + 1) % k]
        if (e0 > east) != (e1 > east):
            n_cross = n0 + (east - e0) * (n1 - n0) / (e1 - e0)
            if north < n_cross:
                inside = not inside
    return inside
