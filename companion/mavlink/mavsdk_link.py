"""The `--link mavsdk` backend for PX4: the mavsdk native binding's telemetry, action and
mavlink_direct plugins behind the same VehicleLink interface as the pymavlink backend."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Coroutine
from types import TracebackType
from typing import Any, Self

from pymavlink.dialects.v20 import common as mavlink

from companion.errors import CommandRejected, UsageError, WaitTimeout
from companion.mavlink import tlog
from companion.mavlink.api import LEAVE_TS1
from companion.mavlink.flavour import Flavour
from companion.mavlink.gate import TelemetryGate
from companion.mavlink.link import TYPE_MASK_VEL_ACC, _result_name
from companion.mavlink.mission_protocol import FENCE, INCLUSION_VERTEX, MissionItem
from companion.mavlink.types import Attitude, GeoPoint, GlobalFix, Kinematics, Vec3, VehicleStatus
from companion.mavlink.url import LinkUrl

log = logging.getLogger(__name__)

_MODE_NAMES = {
    "HOLD": "AUTO.LOITER",
    "TAKEOFF": "AUTO.TAKEOFF",
    "LAND": "AUTO.LAND",
    "RETURN_TO_LAUNCH": "AUTO.RTL",
    "MISSION": "AUTO.MISSION",
    "READY": "AUTO.READY",
    "OFFBOARD": "OFFBOARD",
}


def mavsdk_url(url: LinkUrl) -> str:
    """Our URL in MAVSDK 2+ syntax (udpin://, udpout://, tcpout://, serial://)."""
    return str(url)


_AUTOPILOT_COMPID = 1  # MAV_COMP_ID_AUTOPILOT1: where PX4 sends its telemetry from


def _param_result(exc: Exception) -> str:
    """A ParamError's result by name: the binding gives the enum or its bare number."""
    from mavsdk.asyncio.plugins.param import ParamResult

    res = getattr(exc, "result", None)
    if isinstance(res, int) and not isinstance(res, ParamResult):
        try:
            res = ParamResult(res)
        except ValueError:
            return str(res)
    return str(getattr(res, "name", res))


def _wrong_type(exc: Exception) -> bool:
    """The autopilot holds the parameter in another type (PX4's int32 GF_ACTION asked as a
    float): MAVSDK says WRONG_TYPE or TYPE_MISMATCH (15, seen from PX4 SITL)."""
    return _param_result(exc) in ("WRONG_TYPE", "TYPE_MISMATCH")


class _Fields:
    """A mavlink_direct message as the gate reads it (the pymavlink message interface)."""

    def __init__(self, name: str, sysid: int, compid: int, fields: dict[str, Any]) -> None:
        self._name, self._sysid, self._compid, self._fields = name, sysid, compid, fields

    def get_type(self) -> str:
        return self._name

    def get_srcSystem(self) -> int:  # noqa: N802 - pymavlink's name
        return self._sysid

    def get_srcComponent(self) -> int:  # noqa: N802 - pymavlink's name
        return self._compid

    def __getattr__(self, name: str) -> Any:
        try:
            return self._fields[name]
        except KeyError:
            raise AttributeError(name) from None


class _Reencoder:
    """The tlog (and ``--gcs`` forward) of a MAVSDK link: MAVSDK keeps the raw bytes to itself,
    so what this link reads through mavlink_direct and what it sends are re-encoded with
    pymavlink (the fields are MAVLink's own names) and recorded as received / sent. Only those
    messages are in it: what MAVSDK's plugins read (HEARTBEAT, SYS_STATUS, ...) is not, and
    the sequence numbers are the encoder's."""

    #: MAVSDK's companion-computer identity (its Configuration for COMPANION_COMPUTER)
    OWN = (1, 195)

    def __init__(self, tap: Any) -> None:
        from pymavlink.dialects.v20 import ardupilotmega

        self._tap = tap
        self._dialect = ardupilotmega
        self._codecs: dict[tuple[int, int], Any] = {}
        self.unencodable = 0

    def _encode(self, name: str, src: tuple[int, int], fields: dict[str, Any]) -> bytes | None:
        cls = getattr(self._dialect, f"MAVLink_{name.lower()}_message", None)
        if cls is None:
            self.unencodable += 1
            return None
        codec = self._codecs.get(src)
        if codec is None:
            codec = self._codecs[src] = self._dialect.MAVLink(None, srcSystem=src[0],
                                                              srcComponent=src[1])  # fmt: skip
        try:
            msg = cls(**{f: fields.get(f, 0) for f in cls.fieldnames})
            return bytes(msg.pack(codec))
        except Exception:  # noqa: BLE001 - a field MAVSDK spells otherwise: not recorded
            self.unencodable += 1
            return None

    def received(self, name: str, sysid: int, compid: int, fields: dict[str, Any]) -> None:
        data = self._encode(name, (sysid, compid), fields)
        if data is not None:
            self._tap.received(data)

    def sent(self, name: str, fields: dict[str, Any]) -> None:
        data = self._encode(name, self.OWN, fields)
        if data is not None:
            self._tap.sent(data)


class MavsdkLink:
    """PX4 through MAVSDK. Telemetry comes from the telemetry plugin (armed, flight mode,
    health, landed state, home) and from raw LOCAL_POSITION_NED / GPS_GLOBAL_ORIGIN /
    SYSTEM_TIME (mavlink_direct) for the vehicle clock; arm/takeoff/hold/land go through the
    action plugin; OFFBOARD (DO_SET_MODE) and the vel+acc setpoint go through mavlink_direct,
    since the offboard plugin has no vel+acc setpoint."""

    def __init__(self, url: LinkUrl, *, name: str = "vehicle", telemetry_hz: float = 50.0) -> None:
        self._url = url
        self._name = name
        self._hz = telemetry_hz
        self._entered = False
        self._tg: asyncio.TaskGroup | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._mavsdk: Any = None
        self._system: Any = None
        self._direct: Any = None
        self._tlog: _Reencoder | None = None
        self._sysid = 0
        self._kin: Kinematics | None = None
        self._att: Attitude | None = None
        self._kin_returned = -1.0
        self._kin_event = asyncio.Event()
        self._mode_event = asyncio.Event()
        self._origin_event = asyncio.Event()
        self._statustexts: list[tuple[int, str]] = []
        self._origin: GeoPoint | None = None
        self._home: GeoPoint | None = None
        self._unix_minus_boot: float | None = None
        self._armed = False
        self._mode = ""
        self._landed = 0
        self._gps_ok = False
        self._h_acc_m: float | None = None
        self._home_ok = False
        self._armable = False
        self._count = {"rx": 0, "bad_frames": 0, "tx": 0, "setpoints": 0, "step_answers": 0}
        # MAVSDK has already chosen the system and hides the source address; the gate still
        # checks the component, the numbers and the clock of the raw messages we read
        self._gate = TelemetryGate()

    async def __aenter__(self) -> Self:
        if self._entered:
            raise RuntimeError("MavsdkLink is not re-entrant")
        self._entered = True
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

        tap = tlog.current()
        self._tlog = _Reencoder(tap) if tap is not None else None

        cfg = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        self._mavsdk = Mavsdk(cfg)
        self._tg = asyncio.TaskGroup()
        await self._tg.__aenter__()
        return self

    async def __aexit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        for t in self._tasks:
            t.cancel()
        assert self._tg is not None
        try:
            await self._tg.__aexit__(None, None, None)  # the body's exception propagates as is
        finally:
            if self._direct is not None:
                with contextlib.suppress(Exception):
                    self._direct.destroy()
            if self._mavsdk is not None:
                self._mavsdk.destroy()

    async def wait_connected(self, timeout_s: float) -> None:
        """Discover the autopilot, subscribe, request the streams, then wait (within the same
        ``timeout_s``) for the EKF origin: PX4 sends GPS_GLOBAL_ORIGIN only when asked
        with MAV_CMD_REQUEST_MESSAGE, so the request is repeated until it comes."""
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        deadline = asyncio.get_running_loop().time() + timeout_s
        await self._mavsdk.add_any_connection(mavsdk_url(self._url))
        system = await self._mavsdk.first_autopilot(timeout_s=timeout_s)
        if system is None:
            raise WaitTimeout(f"no autopilot on {self._url} within {timeout_s:g} s (MAVSDK)")
        self._system = system
        self._sysid = await system.get_system_id()
        self._gate.lock((self._sysid, _AUTOPILOT_COMPID), None)
        from mavsdk.autopilot import Autopilot

        ap = await system.autopilot_type()
        if int(ap) != int(Autopilot.PX4):
            raise UsageError(
                f"--link mavsdk drives PX4 only; {self._url} is {Autopilot(int(ap)).name}"
            )
        self._telemetry = TelemetryAsync(system)
        self._direct = MavlinkDirectAsync(system)
        from mavsdk.asyncio.plugins.action import ActionAsync

        self._action = ActionAsync(system)
        assert self._tg is not None
        subs: list[Callable[[], Coroutine[Any, Any, None]]] = [
            self._sub_raw_local,
            self._sub_raw_attitude,
            self._sub_raw_origin,
            self._sub_raw_time,
            self._sub_raw_gps,
            self._sub_armed,
            self._sub_mode,
            self._sub_health,
            self._sub_landed,
            self._sub_home,
            self._sub_statustext,
        ]
        for sub in subs:
            self._tasks.append(self._tg.create_task(sub()))
        for msg_id, hz in ((32, self._hz), (30, 10.0), (242, 1.0), (2, 1.0), (24, 1.0)):
            with contextlib.suppress(CommandRejected, WaitTimeout):
                await self._command(511, float(msg_id), 1e6 / hz)
        try:
            async with asyncio.timeout_at(deadline):
                while self._origin is None:
                    # 512 = MAV_CMD_REQUEST_MESSAGE: 49 GPS_GLOBAL_ORIGIN, 242 HOME_POSITION
                    for msg_id, have in ((49, self._origin), (242, self._home)):
                        if have is None:
                            with contextlib.suppress(CommandRejected, WaitTimeout):
                                await self._command(512, float(msg_id))
                    self._origin_event.clear()
                    with contextlib.suppress(TimeoutError):
                        async with asyncio.timeout(2.0):
                            await self._origin_event.wait()
        except TimeoutError:
            raise WaitTimeout(
                f"no EKF origin (GPS_GLOBAL_ORIGIN) from {self.peer} within {timeout_s:g} s "
                "of connecting (MAVSDK)"
            ) from None

    # -- subscriptions ----------------------------------------------------------------------

    async def _raw(self, name: str) -> AsyncIterator[dict[str, Any]]:
        async for m in self._direct.subscribe_message(name):
            try:
                fields = json.loads(m.fields_json)
            except ValueError:
                self._count["bad_frames"] += 1
                continue
            if not isinstance(fields, dict):
                self._count["bad_frames"] += 1
                continue
            ok, jump = self._gate.admit(
                _Fields(name, m.system_id, m.component_id, fields), time.perf_counter()
            )
            if jump is not None:
                log.warning(
                    "%s: autopilot clock %s (time_boot %.3f s -> %.3f s): re-syncing",
                    self._name, "jumped back: rebooted" if jump.kind == "reboot" else "jumped ahead",
                    jump.from_s, jump.to_s,
                )  # fmt: skip
                self._kin = None
                self._kin_returned = -1.0
                self._unix_minus_boot = None
            if not ok:
                continue
            self._count["rx"] += 1
            if self._tlog is not None:
                self._tlog.received(name, m.system_id, m.component_id, fields)
            yield fields

    async def _sub_raw_local(self) -> None:
        async for f in self._raw("LOCAL_POSITION_NED"):
            rx = time.perf_counter()
            self._kin = Kinematics(
                f["time_boot_ms"] / 1000.0,
                (f["x"], f["y"], f["z"]),
                (f["vx"], f["vy"], f["vz"]),
                rx,
            )
            self._kin_event.set()

    async def _sub_raw_attitude(self) -> None:
        async for f in self._raw("ATTITUDE"):
            self._att = Attitude(f["time_boot_ms"] / 1000.0, f["roll"], f["pitch"], f["yaw"])

    async def _sub_raw_origin(self) -> None:
        async for f in self._raw("GPS_GLOBAL_ORIGIN"):
            self._origin = GeoPoint(f["latitude"] / 1e7, f["longitude"] / 1e7, f["altitude"] / 1e3)
            self._origin_event.set()

    async def _sub_raw_time(self) -> None:
        async for f in self._raw("SYSTEM_TIME"):
            if f["time_unix_usec"] > 0:
                self._unix_minus_boot = f["time_unix_usec"] / 1e6 - f["time_boot_ms"] / 1e3

    async def _sub_raw_gps(self) -> None:
        async for f in self._raw("GPS_RAW_INT"):
            h_acc = f.get("h_acc", 0)  # a MAVLink 2 extension: 0 without an estimate
            fixed = f.get("fix_type", 0) >= 3
            ok = fixed and isinstance(h_acc, int) and 0 < h_acc < 0xFFFFFFFF
            self._h_acc_m = h_acc / 1000.0 if ok else None

    async def _sub_armed(self) -> None:
        async for armed in self._telemetry.subscribe_armed():
            self._armed = bool(armed)

    async def _sub_mode(self) -> None:
        async for mode in self._telemetry.subscribe_flight_mode():
            name = getattr(mode, "name", str(mode)).split(".")[-1]
            self._mode = _MODE_NAMES.get(name, name)
            self._mode_event.set()

    async def _sub_health(self) -> None:
        async for h in self._telemetry.subscribe_health():
            self._gps_ok = bool(h.is_global_position_ok)
            self._home_ok = bool(h.is_home_position_ok)
            self._armable = bool(h.is_armable)

    async def _sub_landed(self) -> None:
        async for st in self._telemetry.subscribe_landed_state():
            self._landed = int(getattr(st, "value", 0))

    async def _sub_statustext(self) -> None:
        async for st in self._telemetry.subscribe_status_text():
            if len(self._statustexts) < 1000:
                sev = getattr(getattr(st, "type", None), "value", 6)
                self._statustexts.append((int(sev), str(st.text)[:200]))

    def mission_protocol(self) -> MavsdkFence:
        """The fence items through MAVSDK's geofence plugin (MavsdkFence)."""
        if self._system is None:
            raise UsageError("link not connected yet: call wait_connected() first")
        return MavsdkFence(self._system, self.peer)

    def take_statustexts(self) -> list[tuple[int, str]]:
        out, self._statustexts = self._statustexts, []
        return out

    async def _sub_home(self) -> None:
        async for h in self._telemetry.subscribe_home():
            self._home = GeoPoint(h.latitude_deg, h.longitude_deg, h.absolute_altitude_m)
            self._origin_event.set()

    # -- the interface ----------------------------------------------------------------------

    @property
    def flavour(self) -> Flavour:
        return Flavour("px4")

    @property
    def peer(self) -> str:
        return f"{self._url} sysid {self._sysid} (MAVSDK)"

    @property
    def sysid(self) -> int:
        return self._sysid

    def status(self) -> VehicleStatus | None:
        if not self._mode:
            return None
        return VehicleStatus(
            armed=self._armed,
            mode=self._mode,
            landed_state=self._landed,
            gps_ok=self._gps_ok,
            prearm_ok=self._armable or self._armed,
            home_set=self._home_ok and self._home is not None,
            h_acc_m=self._h_acc_m,
        )

    def kinematics(self) -> Kinematics | None:
        return self._kin

    def attitude(self) -> Attitude | None:
        return self._att

    def command_delay_s(self) -> float | None:
        return None  # MAVSDK keeps TIMESYNC to itself; the companion flies uncompensated

    def global_fix(self) -> GlobalFix | None:
        return None

    def origin(self) -> GeoPoint | None:
        return self._origin

    def home(self) -> GeoPoint | None:
        return self._home

    def unix_minus_boot_s(self) -> float | None:
        return self._unix_minus_boot

    def counters(self) -> dict[str, int]:
        out = {**self._count, **self._gate.counts}
        if self._tlog is not None:
            out["tlog_unencodable"] = self._tlog.unencodable
        return out

    async def next_kinematics(self, timeout_s: float) -> Kinematics:
        try:
            async with asyncio.timeout(timeout_s):
                while self._kin is None or self._kin.time_boot_s <= self._kin_returned:
                    self._kin_event.clear()
                    await self._kin_event.wait()
        except TimeoutError:
            raise WaitTimeout(
                f"no LOCAL_POSITION_NED from {self.peer} in {timeout_s:g} s"
            ) from None
        self._kin_returned = self._kin.time_boot_s
        return self._kin

    async def _act(self, what: str, call: Callable[[], Awaitable[Any]]) -> None:
        from mavsdk.asyncio.plugins.action import ActionError

        try:
            async with asyncio.timeout(10.0):
                await call()
        except TimeoutError:
            raise WaitTimeout(f"MAVSDK action {what} on {self.peer}") from None
        except ActionError as exc:
            res = getattr(exc.result, "result", exc.result)
            code = int(getattr(res, "value", -1))
            raise CommandRejected(f"action {what}", code, str(res), self.peer) from None

    async def get_param(self, name: str) -> float:
        from mavsdk.asyncio.plugins.param import ParamAsync, ParamError

        param = ParamAsync(self._system)
        try:
            async with asyncio.timeout(10.0):
                try:
                    return float(await param.get_param_float(name))
                except ParamError as exc:
                    if not _wrong_type(exc):
                        raise
                    return float(await param.get_param_int(name))  # e.g. PX4's GF_ACTION
        except TimeoutError:
            raise WaitTimeout(f"parameter {name} from {self.peer}") from None
        except ParamError as exc:
            raise CommandRejected(f"get_param {name}", -1, _param_result(exc), self.peer) from None

    async def set_param(self, name: str, value: float) -> None:
        from mavsdk.asyncio.plugins.param import ParamAsync, ParamError

        param = ParamAsync(self._system)
        try:
            async with asyncio.timeout(10.0):
                try:
                    await param.set_param_float(name, value)
                except ParamError as exc:
                    if not _wrong_type(exc):
                        raise
                    await param.set_param_int(name, int(round(value)))
        except TimeoutError:
            raise WaitTimeout(f"parameter {name} set on {self.peer}") from None
        except ParamError as exc:
            raise CommandRejected(f"set_param {name}", -1, _param_result(exc), self.peer) from None

    async def arm(self) -> None:
        await self._act("arm", self._action.arm)

    async def takeoff(self, alt_rel_m: float) -> None:
        await self._act(
            "set_takeoff_altitude", lambda: self._action.set_takeoff_altitude(alt_rel_m)
        )
        await self.arm()
        home = self._home
        if self.flavour.name == "px4" and home is not None:
            # as the pymavlink link does (link.py, takeoff): the altitude in the command, AMSL.
            # PX4's navigator may still use the old MIS_TAKEOFF_ALT that MAVSDK's takeoff
            # relies on ("Using default takeoff altitude: 2.5 m" on PX4 SITL with --link
            # mavsdk, one vehicle of six). mavlink_direct's JSON has no NaN for "here" and
            # "this yaw" (INVALID_FIELD), so the command names them: home, where the vehicle
            # stands, and the current yaw [deg].
            yaw = math.degrees(self._att.yaw_rad) if self._att is not None else 0.0
            await self._command(22, 0.0, 0.0, 0.0, yaw, home.lat_deg, home.lon_deg,
                                home.alt_m + alt_rel_m)  # fmt: skip
        else:
            await self._act("takeoff", self._action.takeoff)

    async def enter_offboard(self) -> None:
        await self._command(176, 1.0, 6.0, 0.0)
        await self._wait_mode("OFFBOARD")

    async def hold(self) -> None:
        await self._act("hold", self._action.hold)

    async def land(self) -> None:
        await self._act("land", self._action.land)

    async def rtl(self) -> None:
        await self._act("return to launch", self._action.return_to_launch)

    async def _wait_mode(self, mode: str) -> None:
        try:
            async with asyncio.timeout(5.0):
                while self._mode != mode:
                    self._mode_event.clear()
                    await self._mode_event.wait()
        except TimeoutError:
            raise WaitTimeout(f"mode {mode} reported by {self.peer}") from None

    async def _command(self, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        fields = {"target_system": self._sysid, "target_component": 1, "command": command,
                  "confirmation": 0, **{f"param{k + 1}": p[k] for k in range(7)}}  # fmt: skip
        await self._send_command("COMMAND_LONG", command, fields)

    async def _send_command(self, kind: str, command: int, fields: dict[str, Any]) -> None:
        """A ``kind`` (COMMAND_LONG) message through mavlink_direct, until its ACK; recorded in
        the tlog as sent."""
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectError, MavlinkMessage

        msg = MavlinkMessage(kind, 0, 0, self._sysid, 1, json.dumps(fields))
        if self._tlog is not None:
            self._tlog.sent(kind, fields)
        name = f"MAV_CMD {command}"
        try:
            async with asyncio.timeout(10.0):
                ack = await self._direct.send_command(msg)
        except TimeoutError:
            raise WaitTimeout(f"COMMAND_ACK for {name} from {self.peer}") from None
        except MavlinkDirectError as exc:
            raise WaitTimeout(f"COMMAND_ACK for {name} from {self.peer}: {exc}") from None
        result = int(json.loads(ack.fields_json).get("result", -1))
        if result != 0:
            raise CommandRejected(name, result, _result_name(result), self.peer)

    def send_setpoint(self, vel_ned_m_s: Vec3, acc_ned_m_s2: Vec3) -> None:
        if self._kin is None or self._direct is None:
            return
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkMessage

        fields = {
            "time_boot_ms": int(self._kin.time_boot_s * 1000),
            "target_system": self._sysid, "target_component": 1,
            "coordinate_frame": 1, "type_mask": TYPE_MASK_VEL_ACC,
            "x": 0.0, "y": 0.0, "z": 0.0,
            "vx": vel_ned_m_s[0], "vy": vel_ned_m_s[1], "vz": vel_ned_m_s[2],
            "afx": acc_ned_m_s2[0], "afy": acc_ned_m_s2[1], "afz": acc_ned_m_s2[2],
            "yaw": 0.0, "yaw_rate": 0.0,
        }  # fmt: skip
        msg = MavlinkMessage(
            "SET_POSITION_TARGET_LOCAL_NED", 0, 0, self._sysid, 1, json.dumps(fields)
        )
        self._direct._plugin.send_message(msg)  # non-blocking enqueue in the C library
        if self._tlog is not None:
            self._tlog.sent("SET_POSITION_TARGET_LOCAL_NED", fields)
        self._count["setpoints"] += 1
        self._count["tx"] += 1

    def answer_step(self, time_boot_s: float) -> None:
        if self._direct is None:
            return
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkMessage

        fields = {"tc1": 0, "ts1": int(round(time_boot_s * 1000.0)) * 1_000_000}
        msg = MavlinkMessage("TIMESYNC", 0, 0, self._sysid, 1, json.dumps(fields))
        self._direct._plugin.send_message(msg)
        self._count["step_answers"] += 1
        self._count["tx"] += 1

    def leave_lockstep(self) -> None:
        if self._direct is None:
            return
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkMessage

        fields = {"tc1": 0, "ts1": LEAVE_TS1}
        msg = MavlinkMessage("TIMESYNC", 0, 0, self._sysid, 1, json.dumps(fields))
        self._direct._plugin.send_message(msg)
        self._count["tx"] += 1


class MavsdkFence:
    """Fence items through MAVSDK's geofence plugin (download, upload, clear): inclusion
    polygons only (what the companion uploads); other mission types are not this plugin's."""

    TIMEOUT_S = 10.0

    def __init__(self, system: Any, peer: str) -> None:
        from mavsdk.asyncio.plugins.geofence import GeofenceAsync

        self._plugin = GeofenceAsync(system)
        self._peer = peer

    async def _call(self, what: str, mission_type: int, call: Callable[[], Awaitable[Any]]) -> Any:
        from mavsdk.asyncio.plugins.geofence import GeofenceError

        if mission_type != FENCE:
            raise UsageError(
                f"MAVSDK's geofence plugin has fence items only, not type {mission_type}"
            )
        try:
            async with asyncio.timeout(self.TIMEOUT_S):
                return await call()
        except TimeoutError:
            raise WaitTimeout(f"MAVSDK geofence {what} on {self._peer} "
                              f"within {self.TIMEOUT_S:g} s") from None  # fmt: skip
        except GeofenceError as exc:
            res = getattr(exc.result, "result", exc.result)
            code = int(getattr(res, "value", -1))
            raise CommandRejected(f"geofence {what}", code, str(res), self._peer) from None

    async def count(self, mission_type: int) -> int:
        data = await self._call("download", mission_type, self._plugin.download_geofence)
        return sum(len(p.points) for p in data.polygons) + len(data.circles)

    async def download(self, mission_type: int) -> list[MissionItem]:
        """The plugin's polygons as their vertices, its circles as circle items (the fence
        items the autopilot holds, in MAVLink's terms)."""
        from mavsdk.asyncio.plugins.geofence import FenceType

        data = await self._call("download", mission_type, self._plugin.download_geofence)
        out: list[MissionItem] = []
        for poly in data.polygons:
            inclusion = poly.fence_type == FenceType.INCLUSION
            cmd = (
                INCLUSION_VERTEX
                if inclusion
                else mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION
            )
            n = float(len(poly.points))
            out += [MissionItem(cmd, mavlink.MAV_FRAME_GLOBAL, (n, 0.0, 0.0, 0.0),
                                pt.latitude_deg, pt.longitude_deg) for pt in poly.points]  # fmt: skip
        for c in data.circles:
            inclusion = c.fence_type == FenceType.INCLUSION
            cmd = (mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION if inclusion
                   else mavlink.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION)  # fmt: skip
            out.append(MissionItem(cmd, mavlink.MAV_FRAME_GLOBAL, (float(c.radius), 0.0, 0.0, 0.0),
                                   c.point.latitude_deg, c.point.longitude_deg))  # fmt: skip
        return out

    async def upload(self, mission_type: int, items: list[MissionItem]) -> None:
        from mavsdk.asyncio.plugins.geofence import FenceType, GeofenceData, Point, Polygon

        if any(it.command != INCLUSION_VERTEX for it in items):
            raise UsageError("MAVSDK fence upload: inclusion polygon vertices only")
        polygon = Polygon([Point(it.x_deg, it.y_deg) for it in items], FenceType.INCLUSION)
        data = GeofenceData([polygon], [])
        await self._call("upload", mission_type, lambda: self._plugin.upload_geofence(data))

    async def clear(self, mission_type: int) -> None:
        await self._call("clear", mission_type, self._plugin.clear_geofence)
