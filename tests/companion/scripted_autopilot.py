"""A scripted PX4 over a real UDP socket on 127.0.0.1, for link tests of exact timings.

It sends what a connecting companion waits for (HEARTBEAT, GPS_GLOBAL_ORIGIN on request,
LOCAL_POSITION_NED on its own simulated clock), acknowledges every COMMAND_LONG, and answers
PARAM_REQUEST_READ / PARAM_SET through ``on_param``, which a test replaces to delay, hold back
or refuse answers. Everything it receives is kept in ``received`` (message type -> count).
"""

from __future__ import annotations

import asyncio
import contextlib
from collections import Counter
from collections.abc import AsyncIterator, Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.mavlink.codec import MavCodec

PX4_CUSTOM_MODE_HOLD = (4 << 16) | (3 << 24)  # AUTO.LOITER


class ScriptedPx4(asyncio.DatagramProtocol):
    """``clock_rate``: simulated seconds per wall second of the vehicle's ``time_boot``
    (LOCAL_POSITION_NED every 20 ms of wall time)."""

    def __init__(self, link_port: int, clock_rate: float = 1.0) -> None:
        self.addr = ("127.0.0.1", link_port)
        self.clock_rate = clock_rate
        self.t_boot_s = 10.0
        self.params: dict[str, float] = {"MIS_TAKEOFF_ALT": 2.5}
        self.received: Counter[str] = Counter()
        self.codec = MavCodec(1, 1)
        self.transport: asyncio.DatagramTransport | None = None
        self._stepped = asyncio.Event()
        #: PARAM_REQUEST_READ / PARAM_SET -> the PARAM_VALUEs to send (name, value); default:
        #: a read answers the value, a set takes it and answers it
        self.on_param: Callable[[Any], list[tuple[str, float]]] = self.answer

    # -- the script ---------------------------------------------------------------------

    def answer(self, msg: Any) -> list[tuple[str, float]]:
        name = msg.param_id.rstrip("\x00")
        if msg.get_type() == "PARAM_SET":
            self.params[name] = float(msg.param_value)
        return [(name, self.params[name])]

    def send_param(self, name: str, value: float) -> None:
        self.send(
            self.codec.mav.param_value_encode(
                name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32, len(self.params), 0
            )
        )

    async def wait_boot(self, t_boot_s: float) -> None:
        """Until the vehicle's clock has reached ``t_boot_s``."""
        while self.t_boot_s < t_boot_s:
            self._stepped.clear()
            await self._stepped.wait()

    # -- I/O ----------------------------------------------------------------------------

    def send(self, msg: Any) -> None:
        if self.transport is not None:
            self.transport.sendto(self.codec.encode(msg), self.addr)

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        for msg in self.codec.decode(data, datagram=True):
            kind = msg.get_type()
            self.received[kind] += 1
            if kind == "COMMAND_LONG":
                self.send(self.codec.mav.command_ack_encode(msg.command, 0))
                if msg.command == mavlink.MAV_CMD_REQUEST_MESSAGE:
                    self.send(self.codec.mav.gps_global_origin_encode(473977420, 85455940, 488000))
            elif kind in ("PARAM_REQUEST_READ", "PARAM_SET"):
                for name, value in self.on_param(msg):
                    self.send_param(name, value)

    async def _stream(self) -> None:
        n = 0
        while True:
            n += 1
            if n % 25 == 1:
                self.send(
                    self.codec.mav.heartbeat_encode(
                        mavlink.MAV_TYPE_QUADROTOR,
                        mavlink.MAV_AUTOPILOT_PX4,
                        mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                        PX4_CUSTOM_MODE_HOLD,
                        mavlink.MAV_STATE_STANDBY,
                    )  # fmt: skip
                )
            t_ms = int(self.t_boot_s * 1000.0)
            self.send(self.codec.mav.local_position_ned_encode(t_ms, 0, 0, 0, 0, 0, 0))
            await asyncio.sleep(0.02)
            self.t_boot_s += 0.02 * self.clock_rate
            self._stepped.set()


@contextlib.asynccontextmanager
async def scripted_px4(link_port: int, clock_rate: float = 1.0) -> AsyncIterator[ScriptedPx4]:
    loop = asyncio.get_running_loop()
    peer = ScriptedPx4(link_port, clock_rate)
    transport, _ = await loop.create_datagram_endpoint(lambda: peer, local_addr=("127.0.0.1", 0))
    peer.transport = transport
    async with asyncio.TaskGroup() as tg:
        task = tg.create_task(peer._stream())
        try:
            yield peer
        finally:
            task.cancel()
            transport.close()
