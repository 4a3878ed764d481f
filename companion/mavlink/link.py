"""The pymavlink backend: MavCodec over an asyncio transport, heartbeats, streams, commands."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import statistics
import struct
import time
from collections import deque
from collections.abc import AsyncIterator, Callable
from types import TracebackType
from typing import Any, Self

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.errors import CommandRejected, LinkLost, UsageError, WaitTimeout
from companion.mavlink.api import LEAVE_TS1
from companion.mavlink.codec import MavCodec, MAVLinkMessage
from companion.mavlink.flavour import Flavour, ModeRequest, flavour_from_heartbeat
from companion.mavlink.gate import ClockJump, TelemetryGate
from companion.mavlink.mission_protocol import KINDS as MISSION_KINDS
from companion.mavlink.mission_protocol import MissionChannel
from companion.mavlink.transport import Transport, open_transport
from companion.mavlink.types import Attitude, GeoPoint, GlobalFix, Kinematics, Vec3, VehicleStatus
from companion.mavlink.url import LinkUrl

log = logging.getLogger(__name__)

TYPE_MASK_VEL_ACC = 3079  # 0x0C07: ignore position, yaw, yaw rate (DESIGN.md §4)
CLIMBING_M_S = 0.3  # armed and rising this fast: a take-off is under way
_NAN = float("nan")
_INT_PARAM_TYPES = frozenset(range(1, 7))  # MAV_PARAM_TYPE_UINT8 .. INT32
SIGNING_LINK_ID = 1  # this companion's link id in its signed frames (0 is the autopilot's)
#: on the vehicle's clock a wait still ends after this many times its length of wall time
#: (an emulator that stopped stepping must not hang the companion)
VEHICLE_CLOCK_BACKSTOP = 20.0


def _result_name(result: int) -> str:
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else f"MAV_RESULT_{result}"


def _command_name(command: int) -> str:
    entry = mavlink.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None else f"MAV_CMD_{command}"


class MavlinkLink:
    """One autopilot over one transport, pymavlink used as the codec only.

    The link locks onto the first system whose HEARTBEAT names an autopilot (PX4 or ArduPilot):
    that sysid, that component and (UDP) that address. Everything else, and telemetry with a
    non-finite number or a ``time_boot_ms`` off the vehicle's timeline, is dropped and counted
    by reason (companion.mavlink.gate); a confirmed jump back of the clock is a reboot, logged,
    and the link re-syncs. It sends its own HEARTBEAT as an onboard controller (same sysid as
    the vehicle, compid 191) once per second of vehicle time.
    """

    def __init__(
        self,
        url: LinkUrl,
        *,
        telemetry_hz: float = 50.0,
        command_timeout_s: float = 1.0,
        command_retries: int = 5,
        name: str = "vehicle",
        component_id: int = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER,
        signing_key: bytes | None = None,
        provision_signing_key: bytes | None = None,
        vehicle_clock: bool = False,
    ) -> None:
        self._url = url
        # command and parameter waits measured on the vehicle's clock (lockstep: simulated
        # time, which a busy machine slows down) instead of the wall clock
        self._vehicle_clock = vehicle_clock
        self._vdeadlines: list[tuple[float, asyncio.Timeout]] = []
        self._name = name
        self._telemetry_hz = telemetry_hz
        self._cmd_timeout_s = command_timeout_s
        self._cmd_retries = command_retries
        self._compid = component_id
        self._codec = MavCodec(0, component_id)
        if signing_key is not None:  # MAVLink 2 signing: the HEARTBEAT that locks must be signed
            self._codec.enable_signing(signing_key, link_id=SIGNING_LINK_ID, unix_s=time.time())
        self._provision_key = provision_signing_key
        self._transport: Transport | None = None
        self._stack: contextlib.AsyncExitStack | None = None
        self._tg: asyncio.TaskGroup | None = None
        self._hb_task: asyncio.Task[None] | None = None
        self._resync_task: asyncio.Task[None] | None = None
        self._entered = False
        self._flavour: Flavour | None = None
        self._target: tuple[int, int] | None = None
        self._locked = asyncio.Event()
        self._status: VehicleStatus | None = None
        self._armed = False
        self._mode = ""
        self._landed_state = 0
        self._gps_ok = False
        self._h_acc_m: float | None = None
        self._prearm_ok = False
        self._home: GeoPoint | None = None
        self._origin: GeoPoint | None = None
        self._origin_before_reboot: GeoPoint | None = None
        self._kin: Kinematics | None = None
        self._att: Attitude | None = None
        self._kin_returned_t = -1.0
        self._kin_event = asyncio.Event()
        self._hb_event = asyncio.Event()
        self._origin_event = asyncio.Event()
        self._changed = asyncio.Event()  # set on every HEARTBEAT, EXTENDED_SYS_STATE, position
        # why the link is gone (its transport or a loop failed): raised by every wait from
        # then on, instead of the loop's failure cancelling the owner's task
        self._lost: LinkLost | None = None
        self._statustexts: list[tuple[int, str]] = []
        self._second_event = asyncio.Event()
        self._global: GlobalFix | None = None
        self._unix_minus_boot: float | None = None
        self._acks: dict[int, asyncio.Future[int]] = {}
        self._params: dict[str, asyncio.Future[float]] = {}
        self._param_types: dict[str, int] = {}  # MAV_PARAM_TYPE of each PARAM_VALUE seen
        # per parameter, the exchanges that timed out and whose PARAM_VALUE may still come
        self._param_late: dict[str, int] = {}
        self._count: dict[str, int] = {"setpoints": 0, "statustext": 0, "step_answers": 0}
        self._gate = TelemetryGate()
        # TIMESYNC requests in flight: our ts1 -> the freshest telemetry's time_boot at sending
        self._timesync_sent: dict[int, float] = {}
        self._delays: deque[float] = deque(maxlen=9)
        # link quality (preflight): TIMESYNC round trips on our clock, sequence gaps, signing
        self._rtts: deque[float] = deque(maxlen=32)
        self._seq: int | None = None
        self._quality = {"seq_rx": 0, "seq_gaps": 0, "signed_rx": 0}
        self._watched: dict[str, MAVLinkMessage | None] = {}
        self._mission: MissionChannel | None = None

    # -- lifetime -----------------------------------------------------------------------

    def _on_lost(self, why: str) -> None:
        """The link is gone: every wait raises LinkLost from now on (they are woken)."""
        if self._lost is None:
            log.error("%s: link lost: %s", self._name, why)
            self._lost = LinkLost(f"link to {self.peer} lost: {why}")
        for event in (self._kin_event, self._hb_event, self._changed, self._origin_event):
            event.set()
        self._locked.set()

    def check(self) -> None:
        """Raise LinkLost if the link is gone."""
        if self._lost is not None:
            raise self._lost

    async def _guarded(self, loop: Callable[[], Any], what: str) -> None:
        """Run a background loop; its failure makes the link lost (raised to the owner by
        its next wait), it does not cancel the owner's task."""
        try:
            await loop()
        except Exception as exc:  # any failure of the loop: the link cannot go on
            self._on_lost(f"{what} loop failed: {exc!r}")

    async def __aenter__(self) -> Self:
        if self._entered:
            raise RuntimeError("MavlinkLink is not re-entrant")
        self._entered = True
        self._stack = contextlib.AsyncExitStack()
        await self._stack.__aenter__()
        try:
            self._transport = await self._stack.enter_async_context(
                open_transport(self._url, self._on_data, self._on_lost)
            )
            self._gate.expect_address(self._transport.fixed_remote)
            self._tg = await self._stack.enter_async_context(asyncio.TaskGroup())
            self._hb_task = self._tg.create_task(self._guarded(self._heartbeat_loop, "heartbeat"))
        except BaseException:
            await self._stack.__aexit__(None, None, None)
            raise
        return self

    async def __aexit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        assert self._stack is not None
        for task in (self._hb_task, self._resync_task):
            if task is not None:
                task.cancel()
        # the body's own exception propagates as it is (not wrapped in an ExceptionGroup)
        await self._stack.__aexit__(None, None, None)

    # -- the interface --------------------------------------------------------------------

    @property
    def flavour(self) -> Flavour:
        if self._flavour is None:
            raise UsageError("link not connected yet: call wait_connected() first")
        return self._flavour

    @property
    def peer(self) -> str:
        tail = f" sysid {self._target[0]}" if self._target else ""
        return f"{self._url}{tail}"

    @property
    def sysid(self) -> int:
        return self._target[0] if self._target else 0

    def status(self) -> VehicleStatus | None:
        return self._status

    def kinematics(self) -> Kinematics | None:
        return self._kin

    def attitude(self) -> Attitude | None:
        return self._att

    def global_fix(self) -> GlobalFix | None:
        return self._global

    def origin(self) -> GeoPoint | None:
        return self._origin

    def home(self) -> GeoPoint | None:
        return self._home

    def unix_minus_boot_s(self) -> float | None:
        return self._unix_minus_boot

    def counters(self) -> dict[str, int]:
        c = self._codec.counters
        return {
            "rx": c.received,
            "bad_frames": c.bad_frames,
            "tx": c.sent,
            **self._count,
            **self._gate.counts,
            **self._codec.signing_counts(),
        }

    async def wait_connected(self, timeout_s: float) -> None:
        """Wait for an autopilot's HEARTBEAT, request the streams the companion needs, then
        wait (within the same ``timeout_s``) for the EKF origin and the first position:
        ArduCopter SITL sets its origin about 20 s after boot and sends LOCAL_POSITION_NED
        only once its EKF uses GPS (about 40 s); PX4 sends GPS_GLOBAL_ORIGIN only when asked
        (MAV_CMD_REQUEST_MESSAGE), so the request is repeated until it comes."""
        deadline = asyncio.get_running_loop().time() + timeout_s
        try:
            async with asyncio.timeout_at(deadline):
                await self._locked.wait()
            self.check()
        except TimeoutError:
            raise WaitTimeout(
                f"no autopilot HEARTBEAT on {self._url} within {timeout_s:g} s"
            ) from None
        if self._provision_key is not None:
            self._provision_signing(self._provision_key)
        self._send_heartbeat()
        await self._request_streams()
        try:
            async with asyncio.timeout_at(deadline):
                while self._origin is None or self._kin is None:
                    self.check()
                    self._request_missing()
                    event = self._origin_event if self._origin is None else self._kin_event
                    event.clear()
                    with contextlib.suppress(TimeoutError):
                        async with asyncio.timeout(2.0):
                            await event.wait()
        except TimeoutError:
            what = (
                "EKF origin (GPS_GLOBAL_ORIGIN)" if self._origin is None else "LOCAL_POSITION_NED"
            )
            raise WaitTimeout(
                f"no {what} from {self.peer} within {timeout_s:g} s of connecting (no GPS "
                "fix yet, or the estimator is not using GPS: ArduCopter SITL takes ~40 s)"
            ) from None

    def _provision_signing(self, key: bytes) -> None:
        """SETUP_SIGNING to the autopilot (which has no key yet, or this one), then sign and
        verify everything from now on. SETUP_SIGNING has no acknowledgement: if the autopilot
        refuses it, its frames fail verification and the waits below name what is missing."""
        from companion.mavlink.signing import signing_timestamp

        assert self._target is not None
        msg = self._codec.mav.setup_signing_encode(
            self._target[0], self._target[1], list(key), signing_timestamp(time.time())
        )
        for _ in range(3):  # UDP may lose one; the autopilot applies the same key again
            self._send(msg)
        self._codec.enable_signing(key, link_id=SIGNING_LINK_ID, unix_s=time.time())
        log.info("%s: MAVLink 2 signing key sent to %s (SETUP_SIGNING)", self._name, self.peer)

    def _request_missing(self) -> None:
        """MAV_CMD_REQUEST_MESSAGE for the EKF origin and home while we lack them (PX4 sends
        GPS_GLOBAL_ORIGIN only on request; a lost answer is asked for again)."""
        for msg_id, have in (
            (mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, self._origin),
            (mavlink.MAVLINK_MSG_ID_HOME_POSITION, self._home),
        ):
            if have is None:
                self._send(self._command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, msg_id))

    async def next_kinematics(self, timeout_s: float) -> Kinematics:
        try:
            async with asyncio.timeout(timeout_s):
                while self._kin is None or self._kin.time_boot_s <= self._kin_returned_t:
                    self.check()
                    self._kin_event.clear()
                    await self._kin_event.wait()
        except TimeoutError:
            raise WaitTimeout(
                f"no LOCAL_POSITION_NED from {self.peer} within {timeout_s:g} s"
            ) from None
        self._kin_returned_t = self._kin.time_boot_s
        return self._kin

    async def arm(self) -> None:
        """Arm; done once HEARTBEAT says armed, whether or not its COMMAND_ACK came back."""
        await self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, done=lambda: self._armed)
        await self._wait_heartbeat(lambda: self._armed, "armed in HEARTBEAT")

    def taking_off(self) -> bool:
        """Armed and off the ground or climbing (EXTENDED_SYS_STATE, LOCAL_POSITION_NED): a
        take-off under way, whatever became of its COMMAND_ACK."""
        if not self._armed:
            return False
        if self._landed_state in (
            mavlink.MAV_LANDED_STATE_TAKEOFF,
            mavlink.MAV_LANDED_STATE_IN_AIR,
        ):
            return True
        return self._kin is not None and self._kin.vel_ned_m_s[2] < -CLIMBING_M_S

    async def takeoff(self, alt_rel_m: float) -> None:
        fl = self.flavour
        if fl.name == "px4":
            # The altitude goes in the command itself (param7, AMSL: where the vehicle is now
            # plus the climb): PX4's navigator may still use the old MIS_TAKEOFF_ALT when the
            # command comes although PARAM_VALUE already says the new one (SITL, 2 flights of
            # 3: "Using default takeoff altitude: 2.5 m" 0.7 s after the read-back; why PX4
            # had not taken the new value yet was not established). MIS_TAKEOFF_ALT is set
            # too, for a command sent before any GLOBAL_POSITION_INT came.
            await self.set_param("MIS_TAKEOFF_ALT", alt_rel_m)
            await self.arm()
            here = self._global
            alt_amsl = here.alt_m + alt_rel_m if here is not None else _NAN
            await self.command(
                mavlink.MAV_CMD_NAV_TAKEOFF, *([_NAN] * 6), alt_amsl, done=self.taking_off
            )
        else:
            await self.set_mode(fl.offboard)
            await self.arm()
            await self.command(
                mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, _NAN, _NAN, _NAN, alt_rel_m,
                done=self.taking_off,
            )  # fmt: skip

    async def enter_offboard(self) -> None:
        await self.set_mode(self.flavour.offboard)

    async def hold(self) -> None:
        await self.set_mode(self.flavour.hold)

    async def land(self) -> None:
        await self.set_mode(self.flavour.land)

    async def rtl(self) -> None:
        await self.set_mode(self.flavour.rtl)

    def send_setpoint(self, vel_ned_m_s: Vec3, acc_ned_m_s2: Vec3) -> None:
        if self._target is None or self._kin is None:
            return
        msg = self._codec.mav.set_position_target_local_ned_encode(
            int(self._kin.time_boot_s * 1000) & 0xFFFFFFFF,
            self._target[0],
            self._target[1],
            mavlink.MAV_FRAME_LOCAL_NED,
            TYPE_MASK_VEL_ACC,
            0.0,
            0.0,
            0.0,
            *vel_ned_m_s,
            *acc_ned_m_s2,
            0.0,
            0.0,
        )
        self._count["setpoints"] += 1
        self._send(msg)

    def answer_step(self, time_boot_s: float) -> None:
        ts1 = int(round(time_boot_s * 1000.0)) * 1_000_000
        self._count["step_answers"] += 1
        self._send(self._codec.mav.timesync_encode(0, ts1))

    def leave_lockstep(self) -> None:
        self._send(self._codec.mav.timesync_encode(0, LEAVE_TS1))

    # -- commands ---------------------------------------------------------------------------

    async def command(
        self, command: int, *params: float, done: Callable[[], bool] | None = None
    ) -> None:
        """COMMAND_LONG with retries; returns on ACCEPTED, raises CommandRejected otherwise.

        With ``done`` the command is judged by the vehicle's state too, as a retry must be
        (the command ran but its COMMAND_ACK was lost, and the retry is refused because it
        already ran): it has succeeded as soon as ``done()`` holds, before it is sent, while
        its ACK is awaited, after a refusal, and for one more timeout after the last attempt.
        """
        if self._target is None:
            raise UsageError("link not connected yet: call wait_connected() first")
        self.check()
        name = _command_name(command)
        p = list(params) + [0.0] * (7 - len(params))
        if command in self._acks:
            raise UsageError(f"{name} already in flight to {self.peer}")
        fut: asyncio.Future[int] = asyncio.get_running_loop().create_future()
        self._acks[command] = fut

        def judged_done(why: str) -> bool:
            if done is None or not done():
                return False
            log.info("%s: %s done (%s): the vehicle's state says so", self._name, name, why)
            self._count["judged_by_state"] = self._count.get("judged_by_state", 0) + 1
            return True

        try:
            for attempt in range(self._cmd_retries + 1):
                self.check()
                if judged_done("before sending" if attempt == 0 else "its ACK was lost"):
                    return
                self._send(self._command_long(command, *p, confirmation=attempt))
                result: int | None
                try:
                    async with self._timeout(self._cmd_timeout_s):
                        if done is None:
                            result = await asyncio.shield(fut)
                        else:
                            result = await self._ack_or_state(fut, done)
                except TimeoutError:
                    continue
                if result is None:
                    judged_done("no ACK yet")
                    return
                while result == mavlink.MAV_RESULT_IN_PROGRESS:
                    fut = asyncio.get_running_loop().create_future()
                    self._acks[command] = fut
                    try:
                        async with self._timeout(10 * self._cmd_timeout_s):
                            result = await fut
                    except TimeoutError:
                        raise WaitTimeout(
                            f"final COMMAND_ACK for {name} from {self.peer}"
                        ) from None
                if result != mavlink.MAV_RESULT_ACCEPTED:
                    if judged_done(f"answered {_result_name(result)}"):
                        return
                    raise CommandRejected(name, result, _result_name(result), self.peer)
                log.info("%s: %s accepted", self._name, name)
                return
            if done is not None:
                with contextlib.suppress(TimeoutError):
                    async with self._timeout(self._cmd_timeout_s):
                        await self._wait_state(done)
                if judged_done("every ACK was lost"):
                    return
            raise WaitTimeout(
                f"COMMAND_ACK for {name} from {self.peer} "
                f"({self._cmd_retries + 1} attempts, {self._cmd_timeout_s:g} s each)"
            )
        finally:
            self._acks.pop(command, None)

    async def _ack_or_state(self, fut: asyncio.Future[int], done: Callable[[], bool]) -> int | None:
        """The COMMAND_ACK's result, or None as soon as ``done()`` holds (unbounded: the
        caller's deadline bounds it); the ACK future is left for a later attempt."""
        while not fut.done():
            self.check()
            if done():
                return None
            self._changed.clear()
            await self._changed.wait()  # an ACK sets it too
        return fut.result()

    async def _wait_state(self, pred: Callable[[], bool]) -> None:
        """Until ``pred()`` holds, checked on every HEARTBEAT, EXTENDED_SYS_STATE and position
        (unbounded: the caller's deadline bounds it)."""
        while not pred():
            self.check()
            self._changed.clear()
            await self._changed.wait()

    def _command_long(self, command: int, *params: float, confirmation: int = 0) -> MAVLinkMessage:
        assert self._target is not None
        p = list(params) + [0.0] * (7 - len(params))
        return self._codec.mav.command_long_encode(
            self._target[0], self._target[1], command, confirmation, *p
        )

    async def set_mode(self, mode: ModeRequest) -> None:
        """DO_SET_MODE; done once HEARTBEAT's custom_mode says so, ACK or not."""
        await self.command(
            mavlink.MAV_CMD_DO_SET_MODE, mode.param1, mode.param2, mode.param3,
            done=lambda: self._mode == mode.name,
        )  # fmt: skip
        await self._wait_heartbeat(
            lambda: self._mode == mode.name, f"mode {mode.name} in HEARTBEAT"
        )

    async def set_param(self, name: str, value: float) -> None:
        """PARAM_SET in the parameter's own type, verified by read-back: done once a
        PARAM_VALUE with that name carries ``value``. PX4 refuses another type and sends
        integers bytewise (the int's bytes in the float field), so a parameter never read
        before is read first there. A PARAM_VALUE lost on the way back is asked for again
        with PARAM_REQUEST_READ (the set is not sent twice when it took); a read that shows
        the old value means the set was lost, and it is sent again. Raises CommandRejected
        when the autopilot answers the set twice with another value (it kept its own), not
        counting as many such answers as earlier exchanges of that parameter timed out: those
        may be their late PARAM_VALUEs (a busy autopilot answers every read, late)."""
        assert self._target is not None
        if self.flavour.name == "px4" and name not in self._param_types:
            await self.get_param(name)
        kind = self._param_types.get(name, mavlink.MAV_PARAM_TYPE_REAL32)
        raw = value
        if self.flavour.name == "px4" and kind in _INT_PARAM_TYPES:
            raw = struct.unpack("<f", struct.pack("<i", int(round(value))))[0]
        tgt = self._target
        set_msg = self._codec.mav.param_set_encode(tgt[0], tgt[1], name.encode(), raw, kind)
        read_msg = self._codec.mav.param_request_read_encode(tgt[0], tgt[1], name.encode(), -1)

        def same(got: float) -> bool:
            return math.isclose(got, value, rel_tol=1e-5, abs_tol=1e-6)

        kept = 0  # answers to a set that carried another value
        for _ in range(self._cmd_retries + 1):
            got = await self._param_exchange(name, set_msg)
            if got is None:  # the set or its answer was lost: read back
                got = await self._param_exchange(name, read_msg)
                if got is None or not same(got):
                    continue  # nothing came back, or the set never arrived: set again
            elif not same(got):
                if self._param_late.get(name, 0) > 0:
                    self._param_late[name] -= 1
                    continue  # the late answer of an earlier, timed-out exchange: set again
                kept += 1
                if kept >= 2:
                    raise CommandRejected(
                        f"PARAM_SET {name}={value:g}", -1, f"kept {got:g}", self.peer
                    )
                continue  # perhaps a late answer to an earlier read: set again
            return
        raise WaitTimeout(
            f"PARAM_VALUE {name} from {self.peer} ({self._cmd_retries + 1} sets and read-backs)"
        )

    async def _param_exchange(self, name: str, msg: MAVLinkMessage) -> float | None:
        """Send ``msg`` and wait one command timeout for a PARAM_VALUE named ``name``."""
        self.check()
        fut: asyncio.Future[float] = asyncio.get_running_loop().create_future()
        if name in self._params:
            raise UsageError(f"parameter {name} already being set or read on {self.peer}")
        self._params[name] = fut
        try:
            self._send(msg)
            async with self._timeout(self._cmd_timeout_s):
                return await fut
        except TimeoutError:
            self._param_late[name] = self._param_late.get(name, 0) + 1
            return None
        finally:
            self._params.pop(name, None)

    async def get_param(self, name: str) -> float:
        """PARAM_REQUEST_READ until the PARAM_VALUE with that name comes back."""
        assert self._target is not None
        msg = self._codec.mav.param_request_read_encode(
            self._target[0], self._target[1], name.encode(), -1
        )
        for _ in range(self._cmd_retries + 1):
            got = await self._param_exchange(name, msg)
            if got is not None:
                return got
        raise WaitTimeout(f"PARAM_VALUE {name} from {self.peer}")

    @contextlib.asynccontextmanager
    async def _timeout(self, timeout_s: float) -> AsyncIterator[None]:
        """``asyncio.timeout(timeout_s)``, but on the vehicle's clock when the link was made
        with ``vehicle_clock`` (lockstep): a command's or a parameter's answer then has as
        much simulated time as on an idle machine however slowly the machine steps it (on
        the wall clock a busy machine at 0.3x real time turned 150 ms of emulated latency into
        a timed-out read whose late answer was taken for the next set's). The wait ends on
        the first LOCAL_POSITION_NED at or past its deadline, or after
        ``VEHICLE_CLOCK_BACKSTOP`` times its length of wall time."""
        if not self._vehicle_clock or self._kin is None:
            async with asyncio.timeout(timeout_s):
                yield
            return
        async with asyncio.timeout(VEHICLE_CLOCK_BACKSTOP * timeout_s) as cm:
            entry = (self._kin.time_boot_s + timeout_s, cm)
            self._vdeadlines.append(entry)
            try:
                yield
            finally:
                with contextlib.suppress(ValueError):
                    self._vdeadlines.remove(entry)

    def _expire(self, t_boot_s: float) -> None:
        """End the waits whose vehicle-clock deadline is at or before ``t_boot_s``."""
        now = asyncio.get_running_loop().time()
        due = [e for e in self._vdeadlines if e[0] <= t_boot_s]
        for entry in due:
            self._vdeadlines.remove(entry)
            if not entry[1].expired():
                entry[1].reschedule(now)

    async def _wait_heartbeat(self, pred: Any, what: str, timeout_s: float = 5.0) -> None:
        try:
            async with self._timeout(timeout_s):
                while not pred():
                    self.check()
                    self._hb_event.clear()
                    await self._hb_event.wait()
        except TimeoutError:
            raise WaitTimeout(f"{what} from {self.peer} within {timeout_s:g} s") from None

    async def _request_streams(self) -> None:
        fl = self.flavour
        assert self._target is not None
        if fl.needs_stream_requests:
            for stream, hz in (
                (mavlink.MAV_DATA_STREAM_POSITION, self._telemetry_hz),
                (mavlink.MAV_DATA_STREAM_EXTENDED_STATUS, 2),
                (mavlink.MAV_DATA_STREAM_EXTRA1, 4),
            ):
                self._send(
                    self._codec.mav.request_data_stream_encode(
                        self._target[0], self._target[1], stream, int(hz), 1
                    )
                )
        rates = {
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._telemetry_hz,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: 2.0,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
            mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: 10.0,  # the drag estimate (fly/drag.py)
            mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
            # its h_acc widens the start-position check (fly/swarm_view.py: preflight)
            mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
            # not used by the companion: off on this link (-1), to save both ends' CPU
            mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: -1.0,
            mavlink.MAVLINK_MSG_ID_VFR_HUD: -1.0,
            mavlink.MAVLINK_MSG_ID_ALTITUDE: -1.0,  # PX4 streams it at 10 Hz by default
        }
        for msg_id, hz in rates.items():
            interval_us = -1.0 if hz < 0 else 1e6 / hz
            try:
                await self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us)
            except (CommandRejected, WaitTimeout) as exc:
                log.warning("%s: stream request for message %d: %s", self._name, msg_id, exc)

    # -- I/O --------------------------------------------------------------------------------

    def _send(self, msg: MAVLinkMessage) -> None:
        if self._transport is not None:
            self._transport.send(self._codec.encode(msg))

    def _send_heartbeat(self) -> None:
        if self._target is None:
            return
        self._send(
            self._codec.mav.heartbeat_encode(
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                mavlink.MAV_AUTOPILOT_INVALID,
                0,
                0,
                mavlink.MAV_STATE_ACTIVE,
            )
        )

    async def _heartbeat_loop(self) -> None:
        while True:
            self._second_event.clear()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(1.0):
                    await self._second_event.wait()
            self._send_heartbeat()
            if self._target is not None and self._flavour is not None:
                self._request_missing()
                self._send_timesync()

    def _send_timesync(self) -> None:
        """A TIMESYNC request; the answer's tc1 is the vehicle's boot clock when it answered,
        so tc1 - (the freshest telemetry's time when we asked) is how long after a measurement
        a command sent on it reaches the vehicle: telemetry age + downlink + uplink, measured
        on the vehicle's clock (right at any emulator speed-up, and without our own clock)."""
        if self._kin is None:
            return
        ts1 = time.monotonic_ns()
        if len(self._timesync_sent) > 16:
            self._timesync_sent.pop(next(iter(self._timesync_sent)))
        self._timesync_sent[ts1] = self._kin.time_boot_s
        self._send(self._codec.mav.timesync_encode(0, ts1))

    def _on_timesync(self, msg: Any, rx: float) -> None:
        t_asked = self._timesync_sent.pop(msg.ts1, None) if msg.tc1 != 0 else None
        if t_asked is None:  # the autopilot's own request, or not an answer to us
            return
        self._rtts.append((time.monotonic_ns() - msg.ts1) / 1e9)
        delay = msg.tc1 / 1e9 - t_asked
        if 0.0 <= delay < 5.0:
            self._delays.append(delay)

    def command_delay_s(self) -> float | None:
        """Median of the last TIMESYNC delays (see ``_send_timesync``) [s], None before one."""
        return statistics.median(self._delays) if self._delays else None

    def round_trip_s(self) -> float | None:
        """Median TIMESYNC round trip on this machine's clock [s], None before one."""
        return statistics.median(self._rtts) if self._rtts else None

    def quality(self) -> dict[str, int]:
        """Since connecting: messages from our autopilot (``seq_rx``), the sequence numbers
        missing between them (``seq_gaps``: lost on the way) and how many were signed."""
        return dict(self._quality)

    def watch(self, *kinds: str) -> None:
        """Keep the latest message of each of ``kinds`` from our autopilot (``latest``)."""
        for kind in kinds:
            self._watched.setdefault(kind, None)

    def latest(self, kind: str) -> MAVLinkMessage | None:
        """The newest ``kind`` message since ``watch(kind)``, None before one."""
        return self._watched.get(kind)

    def _on_data(self, data: bytes, source: object) -> None:
        if not self._gate.admit_source(source):
            return  # not even decoded: a stranger's bytes cannot disturb the parser's state
        rx = time.perf_counter()
        for msg in self._codec.decode(data, datagram=source is not None):
            self._handle(msg, rx, source)

    def _handle(self, msg: MAVLinkMessage, rx: float, source: object = None) -> bool:
        """Dispatch ``msg``; True when it came from our autopilot and passed the gate."""
        kind = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if self._target is None:
            if kind != "HEARTBEAT":
                return False
            fl = flavour_from_heartbeat(msg.autopilot)
            if fl is None:
                return False
            self._target = src
            self._flavour = fl
            self._codec.mav.srcSystem = src[0]
            self._gate.lock(src, source)
            if source is not None and self._transport is not None:
                self._transport.accept_peer(source)  # the reply address, fixed from now on
            log.info(
                "%s: %s autopilot sysid %d compid %d on %s", self._name, fl.name, *src, self._url
            )
            self._locked.set()
        ok, jump = self._gate.admit(msg, rx)
        if jump is not None:
            self._on_clock_jump(jump)
        if not ok:
            return False
        self._count_sequence(msg)
        if kind in self._watched:
            self._watched[kind] = msg
        handler = _HANDLERS.get(kind)
        if handler is not None:
            handler(self, msg, rx)
        return True

    def _count_sequence(self, msg: MAVLinkMessage) -> None:
        q = self._quality
        seq = msg.get_seq()
        if self._seq is not None:
            q["seq_gaps"] += (seq - self._seq - 1) % 256
        self._seq = seq
        q["seq_rx"] += 1
        if msg.get_signed():
            q["signed_rx"] += 1

    def _on_clock_jump(self, jump: ClockJump) -> None:
        """The vehicle clock moved to a confirmed new timeline: re-sync what depends on it."""
        if jump.kind == "reboot":
            log.warning(
                "%s: autopilot rebooted (time_boot %.3f s -> %.3f s): re-syncing clock, "
                "origin and streams",
                self._name, jump.from_s, jump.to_s,
            )  # fmt: skip
            self._unix_minus_boot = None  # SYSTEM_TIME gives it again
            self._origin_before_reboot, self._origin = self._origin, None  # asked for again
            if self._target is not None:  # home stays set (health) but is asked for again
                self._send(
                    self._command_long(
                        mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION
                    )
                )
            if self._tg is not None and self._flavour is not None:
                if self._resync_task is not None:
                    self._resync_task.cancel()
                # ArduPilot forgets the stream rates across a reboot
                self._resync_task = self._tg.create_task(
                    self._guarded(self._request_streams, "stream request")
                )
        else:
            log.warning(
                "%s: autopilot clock jumped ahead (%.3f s -> %.3f s): re-syncing",
                self._name, jump.from_s, jump.to_s,
            )  # fmt: skip
        self._kin = None
        self._kin_returned_t = -1.0
        self._expire(math.inf)  # the vehicle's clock restarted: its deadlines are meaningless

    def _on_heartbeat(self, msg: Any, rx: float) -> None:
        if (msg.get_srcSystem(), msg.get_srcComponent()) != self._target:
            return
        self._armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        self._mode = self.flavour.mode_name(msg.custom_mode)
        self._update_status()
        self._hb_event.set()
        self._changed.set()

    def _on_local_position(self, msg: Any, rx: float) -> None:
        t = msg.time_boot_ms / 1000.0
        prev = self._kin
        self._kin = Kinematics(t, (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz), rx)
        if self._vdeadlines:
            self._expire(t)
        self._kin_event.set()
        self._changed.set()
        if prev is None or int(t) != int(prev.time_boot_s):
            self._second_event.set()

    def _on_attitude(self, msg: Any, rx: float) -> None:
        self._att = Attitude(msg.time_boot_ms / 1000.0, msg.roll, msg.pitch, msg.yaw)

    def _on_global_position(self, msg: Any, rx: float) -> None:
        self._global = GlobalFix(
            msg.time_boot_ms / 1000.0,
            msg.lat / 1e7,
            msg.lon / 1e7,
            msg.alt / 1000.0,
            msg.relative_alt / 1000.0,
            (msg.vx / 100.0, msg.vy / 100.0, msg.vz / 100.0),
        )

    def _on_origin(self, msg: Any, rx: float) -> None:
        self._origin = GeoPoint(msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1000.0)
        before, self._origin_before_reboot = self._origin_before_reboot, None
        if before is not None and before != self._origin:
            log.warning(
                "%s: the EKF origin moved across the reboot (%s -> %s)", self._name, before,
                self._origin,
            )  # fmt: skip
        self._origin_event.set()

    def _on_home(self, msg: Any, rx: float) -> None:
        self._home = GeoPoint(msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1000.0)
        self._origin_event.set()
        self._update_status()

    def _on_gps_raw(self, msg: Any, rx: float) -> None:
        # h_acc is a MAVLink 2 extension (0 from a sender without it, or without an estimate)
        h_acc = getattr(msg, "h_acc", 0)
        fixed = msg.fix_type >= mavlink.GPS_FIX_TYPE_3D_FIX
        h_acc_m = h_acc / 1000.0 if fixed and 0 < h_acc < 0xFFFFFFFF else None
        if h_acc_m != self._h_acc_m:
            self._h_acc_m = h_acc_m
            self._update_status()

    def _on_sys_status(self, msg: Any, rx: float) -> None:
        gps = mavlink.MAV_SYS_STATUS_SENSOR_GPS
        self._gps_ok = bool(msg.onboard_control_sensors_health & gps)
        prearm = mavlink.MAV_SYS_STATUS_PREARM_CHECK
        if msg.onboard_control_sensors_present & prearm:
            self._prearm_ok = bool(msg.onboard_control_sensors_health & prearm)
        else:
            self._prearm_ok = True
        self._update_status()

    def _on_ext_state(self, msg: Any, rx: float) -> None:
        self._landed_state = msg.landed_state
        self._update_status()
        self._changed.set()

    def _on_system_time(self, msg: Any, rx: float) -> None:
        if msg.time_unix_usec > 0:
            self._unix_minus_boot = msg.time_unix_usec / 1e6 - msg.time_boot_ms / 1000.0

    def _on_ack(self, msg: Any, rx: float) -> None:
        if msg.target_system not in (0, self._codec.mav.srcSystem):
            return
        if msg.target_component not in (0, self._compid):
            return
        fut = self._acks.get(msg.command)
        if fut is not None and not fut.done():
            fut.set_result(msg.result)
            self._changed.set()

    def _on_param(self, msg: Any, rx: float) -> None:
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
        name = name.rstrip("\x00")
        value = float(msg.param_value)
        if msg.param_type in _INT_PARAM_TYPES and self._flavour is not None:
            self._param_types[name] = msg.param_type
            if self._flavour.name == "px4":  # bytewise: the int's bytes in the float
                value = float(struct.unpack("<i", struct.pack("<f", value))[0])
        elif 0 < msg.param_type <= 10:
            self._param_types[name] = msg.param_type
        fut = self._params.get(name)
        if fut is not None and not fut.done():
            fut.set_result(value)
        elif self._param_late.get(name, 0) > 0:
            self._param_late[name] -= 1  # a timed-out exchange's answer, between exchanges

    def _on_statustext(self, msg: Any, rx: float) -> None:
        self._count["statustext"] += 1
        text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("utf-8", "replace")
        text = text.rstrip("\x00")[:200]
        log.info("%s: autopilot says: %s", self._name, text)
        if len(self._statustexts) < 1000:  # bounded: a chatty or hostile peer cannot grow it
            self._statustexts.append((int(msg.severity), text))

    def mission_protocol(self) -> MissionChannel:
        """The mission protocol to this autopilot (companion.mavlink.mission_protocol), with
        this link's command timeout and retries."""
        if self._target is None:
            raise UsageError("link not connected yet: call wait_connected() first")
        if self._mission is None:
            self._mission = MissionChannel(
                self._codec.mav, self._send, self._target, self.peer,
                timeout_s=self._cmd_timeout_s, retries=self._cmd_retries, check=self.check,
            )  # fmt: skip
        return self._mission

    def _on_mission(self, msg: Any, rx: float) -> None:
        if msg.target_system not in (0, self._codec.mav.srcSystem):
            return
        if msg.target_component not in (0, self._compid):
            return
        if self._mission is not None:
            self._mission.feed(msg)

    def take_statustexts(self) -> list[tuple[int, str]]:
        out, self._statustexts = self._statustexts, []
        return out

    def _update_status(self) -> None:
        self._status = VehicleStatus(
            armed=self._armed,
            mode=self._mode,
            landed_state=self._landed_state,
            gps_ok=self._gps_ok,
            prearm_ok=self._prearm_ok,
            home_set=self._home is not None,
            h_acc_m=self._h_acc_m,
        )


_HANDLERS = {
    "HEARTBEAT": MavlinkLink._on_heartbeat,
    "LOCAL_POSITION_NED": MavlinkLink._on_local_position,
    "GLOBAL_POSITION_INT": MavlinkLink._on_global_position,
    "ATTITUDE": MavlinkLink._on_attitude,
    "TIMESYNC": MavlinkLink._on_timesync,
    "GPS_GLOBAL_ORIGIN": MavlinkLink._on_origin,
    "HOME_POSITION": MavlinkLink._on_home,
    "SYS_STATUS": MavlinkLink._on_sys_status,
    "GPS_RAW_INT": MavlinkLink._on_gps_raw,
    "EXTENDED_SYS_STATE": MavlinkLink._on_ext_state,
    "SYSTEM_TIME": MavlinkLink._on_system_time,
    "COMMAND_ACK": MavlinkLink._on_ack,
    "PARAM_VALUE": MavlinkLink._on_param,
    "STATUSTEXT": MavlinkLink._on_statustext,
    **dict.fromkeys(MISSION_KINDS, MavlinkLink._on_mission),
}
