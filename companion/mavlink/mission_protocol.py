"""The MAVLink mission protocol (https://mavlink.io/en/services/mission.html), the GCS side,
for one ``mission_type`` at a time: how many items the autopilot holds, a download, an upload, a
clear.

The companion drives every retry (the autopilot may re-request on its own too; a duplicate is
answered again): an upload sends MISSION_COUNT, answers each MISSION_REQUEST_INT (or legacy
MISSION_REQUEST) with its MISSION_ITEM_INT and ends on MISSION_ACK; a message that does not
come back within one timeout has the last one sent again (the count, or the last item, which
the autopilot answers with the next request or its ACK again). A read sends
MISSION_REQUEST_LIST for the MISSION_COUNT and ends the download with a MISSION_ACK (ACCEPTED
for a count of 0, OPERATION_CANCELLED when there are items: only the count is wanted). A download
goes on from the MISSION_COUNT with a MISSION_REQUEST_INT per item, each answered by its
MISSION_ITEM_INT, and ends with MISSION_ACK ACCEPTED. A clear is
MISSION_CLEAR_ALL until its MISSION_ACK. Refusals raise CommandRejected with the MAV_MISSION
result; silence raises WaitTimeout naming what was awaited and from whom.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from pymavlink.dialects.v20 import common as mavlink

from companion.errors import CommandRejected, WaitTimeout

FENCE = mavlink.MAV_MISSION_TYPE_FENCE
INCLUSION_VERTEX = mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
_TYPE_NAMES = {mavlink.MAV_MISSION_TYPE_MISSION: "mission", FENCE: "fence",
               mavlink.MAV_MISSION_TYPE_RALLY: "rally"}  # fmt: skip
#: what the GCS side of a transfer receives
KINDS = frozenset(
    {"MISSION_COUNT", "MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK", "MISSION_ITEM_INT"}
)


@dataclass(frozen=True, slots=True)
class MissionItem:
    """One MISSION_ITEM_INT: ``x``/``y`` latitude/longitude [deg] (sent as degE7), ``z`` [m]."""

    command: int
    frame: int
    params: tuple[float, float, float, float]
    x_deg: float
    y_deg: float
    z_m: float = 0.0


class MissionItems(Protocol):
    """What the fence upload needs of a link's mission protocol (MissionChannel here; the
    MAVSDK link's geofence plugin): the count, a download, an upload, a clear of one type."""

    async def count(self, mission_type: int) -> int: ...

    async def download(self, mission_type: int) -> list[MissionItem]: ...

    async def upload(self, mission_type: int, items: list[MissionItem]) -> None: ...

    async def clear(self, mission_type: int) -> None: ...


def _result_name(result: int) -> str:
    entry = mavlink.enums["MAV_MISSION_RESULT"].get(result)
    return entry.name if entry is not None else str(result)


class MissionChannel:
    """The mission protocol to one autopilot over a link: ``send`` encodes and sends a
    message, ``feed`` is given every MISSION_* message of ``KINDS`` addressed to us."""

    def __init__(
        self,
        mav: Any,
        send: Callable[[Any], None],
        target: tuple[int, int],
        peer: str,
        *,
        timeout_s: float,
        retries: int,
        check: Callable[[], None] = lambda: None,
    ) -> None:
        self._mav = mav
        self._send = send
        self._target = target
        self._peer = peer
        self._timeout_s = timeout_s
        self._retries = retries
        self._check = check
        self._inbox: asyncio.Queue[Any] | None = None
        self._type = -1
        self._busy = asyncio.Lock()

    def feed(self, msg: Any) -> None:
        """A MISSION_* message from the autopilot: kept only while a transfer of its type runs
        (the queue is that transfer's, and a transfer is a few messages)."""
        if self._inbox is not None and getattr(msg, "mission_type", 0) == self._type:
            self._inbox.put_nowait(msg)

    async def _next(self) -> Any | None:
        """The next message of the running transfer, None after one timeout."""
        assert self._inbox is not None
        self._check()
        try:
            async with asyncio.timeout(self._timeout_s):
                return await self._inbox.get()
        except TimeoutError:
            return None

    def _what(self, mission_type: int) -> str:
        return f"{_TYPE_NAMES.get(mission_type, str(mission_type))} items"

    async def _transfer(self, mission_type: int, first: Any, done: Callable[[Any], Any]) -> Any:
        """Send ``first``; each message back goes to ``done(msg)``, which returns a result (the
        end), None (keep waiting) or a message to send (and resend after a silence)."""
        async with self._busy:
            self._inbox, self._type = asyncio.Queue(), mission_type
            try:
                last, misses = first, 0
                self._send(last)
                while True:
                    msg = await self._next()
                    if msg is None:
                        misses += 1
                        if misses > self._retries:
                            raise WaitTimeout(
                                f"{_reply_name(last)} for the {self._what(mission_type)} from "
                                f"{self._peer} ({self._retries + 1} attempts, "
                                f"{self._timeout_s:g} s each)"
                            )
                        self._send(last)
                        continue
                    out = done(msg)
                    if isinstance(out, _Send):
                        last, misses = out.msg, 0
                        self._send(last)
                    elif out is not None:
                        return out
            finally:
                self._inbox, self._type = None, -1

    async def count(self, mission_type: int) -> int:
        """How many items of ``mission_type`` the autopilot holds (MISSION_REQUEST_LIST)."""
        t = self._target
        ask = self._mav.mission_request_list_encode(t[0], t[1], mission_type)
        what = f"MISSION_REQUEST_LIST ({self._what(mission_type)})"

        def done(msg: Any) -> Any:
            if msg.get_type() == "MISSION_COUNT":
                return int(msg.count)
            if msg.get_type() == "MISSION_ACK" and msg.type != mavlink.MAV_MISSION_ACCEPTED:
                raise CommandRejected(what, msg.type, _result_name(msg.type), self._peer)
            return None

        n: int = await self._transfer(mission_type, ask, done)
        # end the download the protocol's way: PX4 keeps it open until it hears an ACK, and
        # refuses the next transaction meanwhile ("WPM: IGN MISSION_COUNT: Busy", answered
        # with MAV_MISSION_ERROR, seen on PX4 SITL after a count of 0 left unanswered)
        result = mavlink.MAV_MISSION_OPERATION_CANCELLED if n > 0 else mavlink.MAV_MISSION_ACCEPTED
        self._send(self._mav.mission_ack_encode(t[0], t[1], result, mission_type))
        return n

    async def download(self, mission_type: int) -> list[MissionItem]:
        """Every ``mission_type`` item the autopilot holds, in order."""
        t = self._target
        what = f"MISSION_REQUEST_LIST ({self._what(mission_type)})"
        items: list[MissionItem] = []
        count = -1

        def ask(seq: int) -> _Send:
            return _Send(self._mav.mission_request_int_encode(t[0], t[1], seq, mission_type))

        def done(msg: Any) -> Any:
            nonlocal count
            kind = msg.get_type()
            if kind == "MISSION_ACK" and msg.type != mavlink.MAV_MISSION_ACCEPTED:
                raise CommandRejected(what, msg.type, _result_name(msg.type), self._peer)
            if kind == "MISSION_COUNT" and count < 0:
                count = int(msg.count)
                return items if count == 0 else ask(0)
            if kind == "MISSION_ITEM_INT" and msg.seq == len(items) and count > 0:
                items.append(
                    MissionItem(
                        int(msg.command),
                        int(msg.frame),
                        (
                            float(msg.param1),
                            float(msg.param2),
                            float(msg.param3),
                            float(msg.param4),
                        ),
                        msg.x / 1e7,
                        msg.y / 1e7,
                        float(msg.z),
                    )  # fmt: skip
                )
                return items if len(items) == count else ask(len(items))
            return None  # a duplicate, or what an earlier transfer left

        got: list[MissionItem] = await self._transfer(
            mission_type, self._mav.mission_request_list_encode(t[0], t[1], mission_type), done
        )
        self._send(self._mav.mission_ack_encode(t[0], t[1], mavlink.MAV_MISSION_ACCEPTED,
                                                mission_type))  # fmt: skip
        return got

    async def upload(self, mission_type: int, items: list[MissionItem]) -> None:
        """Replace the autopilot's ``mission_type`` items with ``items``."""
        t = self._target
        encoded = [
            self._mav.mission_item_int_encode(
                t[0], t[1], seq, it.frame, it.command, 0, 1, *it.params,
                round(it.x_deg * 1e7), round(it.y_deg * 1e7), it.z_m, mission_type,
            )
            for seq, it in enumerate(items)
        ]  # fmt: skip
        what = f"MISSION_COUNT ({self._what(mission_type)})"

        def done(msg: Any) -> Any:
            kind = msg.get_type()
            if kind == "MISSION_ACK":
                if msg.type != mavlink.MAV_MISSION_ACCEPTED:
                    raise CommandRejected(what, msg.type, _result_name(msg.type), self._peer)
                return True
            if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and msg.seq < len(encoded):
                return _Send(encoded[msg.seq])
            return None

        await self._transfer(
            mission_type, self._mav.mission_count_encode(t[0], t[1], len(items), mission_type),
            done,
        )  # fmt: skip

    async def clear(self, mission_type: int) -> None:
        """MISSION_CLEAR_ALL of ``mission_type`` until it is acknowledged."""
        t = self._target
        what = f"MISSION_CLEAR_ALL ({self._what(mission_type)})"

        def done(msg: Any) -> Any:
            if msg.get_type() != "MISSION_ACK":
                return None
            if msg.type != mavlink.MAV_MISSION_ACCEPTED:
                raise CommandRejected(what, msg.type, _result_name(msg.type), self._peer)
            return True

        await self._transfer(
            mission_type, self._mav.mission_clear_all_encode(t[0], t[1], mission_type), done
        )


@dataclass(frozen=True, slots=True)
class _Send:
    msg: Any


def _reply_name(sent: Any) -> str:
    """What answers ``sent`` in the protocol (for a timeout's message)."""
    return {
        "MISSION_REQUEST_LIST": "MISSION_COUNT",
        "MISSION_COUNT": "MISSION_REQUEST_INT",
        "MISSION_ITEM_INT": "MISSION_REQUEST_INT / MISSION_ACK",
        "MISSION_CLEAR_ALL": "MISSION_ACK",
    }.get(sent.get_type(), "an answer")
