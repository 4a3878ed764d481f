"""FakeVehicleLink: the VehicleLink protocol over a FakeVehicle, stepped on the event loop's clock.

``async with FakeVehicleLink(...) as link`` starts its one loop (in its own TaskGroup): every
``1 / telemetry_hz`` s of loop time it steps the vehicle and publishes a LOCAL_POSITION_NED
sample (latest value wins). Commands take ``ack_delay_s`` to be answered and follow the real
links' contract (companion.mavlink.link.MavlinkLink.command): ``CommandRejected`` with the
MAVLink result when refused, ``WaitTimeout`` naming what was awaited when no answer came in
``retries + 1`` attempts of ``ack_timeout_s``, and a command whose ACK is lost succeeds as
soon as the vehicle's state says it was done (counted as ``judged_by_state``).

Knobs a test turns: ``refuse(name, result)``, ``drop_ack(name)`` (done, its ACK lost),
``drop_command(name)`` (lost on the way: not done), ``inject_nan()`` (the next sample's
position is NaN), ``go_silent()`` (telemetry stops and commands go unanswered; the vehicle
flies on as its autopilot does without setpoints). Command names: ``arm``, ``takeoff``,
``mode`` (``arg`` the mode's name), ``param_set`` and ``param_get`` (``arg`` the parameter).
What it saw: ``commands`` (every attempt, with its fate) and ``setpoints`` (every one sent).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Literal, Self

import numpy as np

from companion.errors import CommandRejected, UsageError, WaitTimeout
from companion.mavlink.flavour import Flavour
from companion.mavlink.mission_protocol import MissionItems
from companion.mavlink.types import Attitude, GeoPoint, GlobalFix, Kinematics, Vec3, VehicleStatus
from companion.testing.vehicle import (
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    RESULT_NAMES,
    FakeVehicle,
)

CommandName = Literal["arm", "takeoff", "mode", "param_set", "param_get"]
Fate = Literal["accepted", "refused", "ack_lost", "lost", "unanswered"]
MAV_NAMES: dict[str, str] = {
    "arm": "MAV_CMD_COMPONENT_ARM_DISARM",
    "takeoff": "MAV_CMD_NAV_TAKEOFF",
    "mode": "MAV_CMD_DO_SET_MODE",
    "param_set": "PARAM_SET",
    "param_get": "PARAM_REQUEST_READ",
}
#: UNIX time of the event loop's time 0 on every fake (their clocks agree, as GPS time does).
UNIX_EPOCH_S = 1_700_000_000.0


@dataclass(frozen=True, slots=True)
class SentCommand:
    """One attempt at a command: loop time [s], name, argument, and what became of it."""

    t_s: float
    name: CommandName
    arg: str | float | None
    fate: Fate
    result: int | None = None


@dataclass(frozen=True, slots=True)
class SentSetpoint:
    """One setpoint sent: vehicle time [s], NED velocity [m/s] and acceleration [m/s^2]."""

    time_boot_s: float
    vel_ned_m_s: Vec3
    acc_ned_m_s2: Vec3


@dataclass(slots=True)
class _Knob:
    name: CommandName
    arg: str | float | None
    what: Literal["refuse", "drop_ack", "drop_command"]
    result: int
    times: int | None  # None: for ever


class FakeVehicleLink:
    """One fake autopilot at EKF ``origin`` (where ``vehicle`` stands at boot), seen as a link.

    ``clock`` stamps ``rx_perf_s`` (give the companion the same one: its latency figures are
    then on that clock); ``boot_s`` is how long the vehicle has been up when the link opens.
    """

    def __init__(
        self,
        origin: GeoPoint,
        vehicle: FakeVehicle | None = None,
        *,
        name: str = "fake",
        sysid: int = 1,
        telemetry_hz: float = 50.0,
        ack_delay_s: float = 0.02,
        ack_timeout_s: float = 1.0,
        retries: int = 2,
        boot_s: float = 10.0,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.vehicle = vehicle or FakeVehicle()
        self._origin = origin
        self._name = name
        self._sysid = sysid
        self.telemetry_hz = telemetry_hz
        self.ack_delay_s = ack_delay_s
        self.ack_timeout_s = ack_timeout_s
        self.retries = retries
        self._boot_s = boot_s
        self._clock = clock
        self.commands: list[SentCommand] = []
        self.setpoints: list[SentSetpoint] = []
        self._knobs: list[_Knob] = []
        self._nan_pending = 0
        self.silent = False
        self._kin: Kinematics | None = None
        self._status: VehicleStatus | None = None
        self._kin_returned_t = -math.inf
        self._sample = asyncio.Event()
        self._boot_at = 0.0  # loop time at boot
        self._entered = False
        self._tg: asyncio.TaskGroup | None = None
        self._task: asyncio.Task[None] | None = None
        self._statustexts: list[tuple[int, str]] = []
        self._count: dict[str, int] = {
            "samples": 0,
            "nan_samples": 0,
            "setpoints": 0,
            "judged_by_state": 0,
            "step_answers": 0,
        }

    # -- knobs ------------------------------------------------------------------------------

    def refuse(
        self,
        name: CommandName,
        result: int = MAV_RESULT_DENIED,
        *,
        arg: str | float | None = None,
        times: int | None = None,
    ) -> None:
        """Answer ``name`` (with ``arg``, or any) with ``result`` instead of doing it."""
        self._knobs.append(_Knob(name, arg, "refuse", result, times))

    def drop_ack(
        self, name: CommandName, *, arg: str | float | None = None, times: int = 1
    ) -> None:
        """Do ``name`` but lose its ACK (``times`` attempts)."""
        self._knobs.append(_Knob(name, arg, "drop_ack", MAV_RESULT_ACCEPTED, times))

    def drop_command(
        self, name: CommandName, *, arg: str | float | None = None, times: int | None = 1
    ) -> None:
        """Lose ``name`` on the way to the vehicle (``times`` attempts; None: every one)."""
        self._knobs.append(_Knob(name, arg, "drop_command", MAV_RESULT_ACCEPTED, times))

    def inject_nan(self, count: int = 1) -> None:
        """The next ``count`` samples carry a NaN position."""
        self._nan_pending += count

    def go_silent(self) -> None:
        """The link goes quiet: no telemetry, no answers (the vehicle flies on by itself)."""
        self.silent = True

    def seen(self, name: CommandName, fate: Fate | None = None) -> list[SentCommand]:
        """The attempts at ``name`` (with that fate) so far."""
        return [c for c in self.commands if c.name == name and (fate is None or c.fate == fate)]

    # -- lifetime ---------------------------------------------------------------------------

    async def __aenter__(self) -> Self:
        if self._entered:
            raise RuntimeError("FakeVehicleLink is not re-entrant")
        self._entered = True
        loop = asyncio.get_running_loop()
        self._boot_at = loop.time() - self._boot_s
        self.vehicle.t_s = self._boot_s
        self._tg = asyncio.TaskGroup()
        await self._tg.__aenter__()
        self._publish()  # connected: its first sample is in, as after wait_connected
        self._task = self._tg.create_task(self._telemetry())
        return self

    async def __aexit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        assert self._tg is not None and self._task is not None
        self._task.cancel()
        await self._tg.__aexit__(None, None, None)

    async def _telemetry(self) -> None:
        loop = asyncio.get_running_loop()
        period = 1.0 / self.telemetry_hz
        deadline = loop.time()
        while True:
            deadline += period
            await asyncio.sleep(max(0.0, deadline - loop.time()))
            self.vehicle.step(period)
            if not self.silent:
                self._publish()

    def _publish(self) -> None:
        """The vehicle's state now as the latest sample (the first one NaN when asked)."""
        v = self.vehicle
        pos = (float(v.pos_ned_m[0]), float(v.pos_ned_m[1]), float(v.pos_ned_m[2]))
        if self._nan_pending > 0:
            self._nan_pending -= 1
            self._count["nan_samples"] += 1
            pos = (math.nan, pos[1], pos[2])
        vel = (float(v.vel_ned_m_s[0]), float(v.vel_ned_m_s[1]), float(v.vel_ned_m_s[2]))
        t = asyncio.get_running_loop().time() - self._boot_at
        self._kin = Kinematics(t, pos, vel, rx_perf_s=self._clock())
        self._status = VehicleStatus(
            armed=v.armed,
            mode=v.mode,
            landed_state=v.landed_state,
            gps_ok=True,
            prearm_ok=v.prearm_ok,
            home_set=True,
        )
        self._count["samples"] += 1
        self._sample.set()

    # -- what the link knows ----------------------------------------------------------------

    @property
    def flavour(self) -> Flavour:
        return self.vehicle.modes

    @property
    def peer(self) -> str:
        return f"fake://{self._name}"

    @property
    def sysid(self) -> int:
        return self._sysid

    def status(self) -> VehicleStatus | None:
        """As of the last sample (a silent link's is the last heard)."""
        return self._status

    def kinematics(self) -> Kinematics | None:
        return self._kin

    def global_fix(self) -> GlobalFix | None:
        return None

    def attitude(self) -> Attitude | None:
        return None

    def command_delay_s(self) -> float | None:
        return None

    def origin(self) -> GeoPoint | None:
        return self._origin

    def home(self) -> GeoPoint | None:
        return self._origin

    def unix_minus_boot_s(self) -> float | None:
        return UNIX_EPOCH_S + self._boot_at

    def counters(self) -> dict[str, int]:
        return dict(self._count)

    def mission_protocol(self) -> MissionItems | None:
        return None

    def take_statustexts(self) -> list[tuple[int, str]]:
        out, self._statustexts = self._statustexts, []
        return out

    async def next_kinematics(self, timeout_s: float) -> Kinematics:
        try:
            async with asyncio.timeout(timeout_s):
                while self._kin is None or self._kin.time_boot_s <= self._kin_returned_t:
                    self._sample.clear()
                    await self._sample.wait()
        except TimeoutError:
            raise WaitTimeout(
                f"no LOCAL_POSITION_NED from {self.peer} within {timeout_s:g} s"
            ) from None
        self._kin_returned_t = self._kin.time_boot_s
        return self._kin

    # -- setpoints and lockstep -------------------------------------------------------------

    def send_setpoint(self, vel_ned_m_s: Vec3, acc_ned_m_s2: Vec3) -> None:
        if self._kin is None:
            return
        self._count["setpoints"] += 1
        self.setpoints.append(SentSetpoint(self._kin.time_boot_s, vel_ned_m_s, acc_ned_m_s2))
        if not self.silent:
            self.vehicle.setpoint(np.array(vel_ned_m_s), np.array(acc_ned_m_s2))

    def answer_step(self, time_boot_s: float) -> None:
        self._count["step_answers"] += 1

    def leave_lockstep(self) -> None:
        pass

    # -- commands ---------------------------------------------------------------------------

    async def arm(self) -> None:
        v = self.vehicle
        await self._command("arm", None, v.arm, done=lambda: v.armed)

    async def takeoff(self, alt_rel_m: float) -> None:
        """The flavour's sequence (MavlinkLink.takeoff): PX4 MIS_TAKEOFF_ALT, arm, NAV_TAKEOFF;
        ArduCopter GUIDED, arm, NAV_TAKEOFF; done once it climbs, ACK or not."""
        v = self.vehicle
        if v.flavour == "px4":
            await self.set_param("MIS_TAKEOFF_ALT", alt_rel_m)
            await self.arm()
        else:
            await self._set_mode(v.modes.offboard.name)
            await self.arm()

        def taking_off() -> bool:
            return v.armed and (v.landed_state in (2, 3) or v.vel_ned_m_s[2] < -0.3)

        await self._command("takeoff", alt_rel_m, lambda: v.takeoff(alt_rel_m), done=taking_off)

    async def enter_offboard(self) -> None:
        await self._set_mode(self.flavour.offboard.name)

    async def hold(self) -> None:
        await self._set_mode(self.flavour.hold.name)

    async def land(self) -> None:
        await self._set_mode(self.flavour.land.name)

    async def rtl(self) -> None:
        await self._set_mode(self.flavour.rtl.name)

    async def _set_mode(self, name: str) -> None:
        v = self.vehicle
        await self._command("mode", name, lambda: v.set_mode(name), done=lambda: v.mode == name)

    async def get_param(self, name: str) -> float:
        params = self.vehicle.params

        def read() -> int | None:
            return MAV_RESULT_ACCEPTED if name in params else None  # unknown: no answer

        await self._command("param_get", name, read, what=f"PARAM_VALUE {name}")
        return params[name]

    async def set_param(self, name: str, value: float) -> None:
        params = self.vehicle.params

        def write() -> int:
            params[name] = float(value)
            return MAV_RESULT_ACCEPTED

        await self._command("param_set", name, write, what=f"PARAM_VALUE {name}")

    def _knob(self, name: CommandName, arg: str | float | None) -> _Knob | None:
        for k in self._knobs:
            if k.name == name and (k.arg is None or k.arg == arg) and k.times != 0:
                if k.times is not None:
                    k.times -= 1
                return k
        return None

    async def _command(
        self,
        name: CommandName,
        arg: str | float | None,
        do: Callable[[], int | None],
        *,
        done: Callable[[], bool] | None = None,
        what: str | None = None,
    ) -> None:
        loop = asyncio.get_running_loop()
        mav = MAV_NAMES[name]
        if self._kin is None:
            raise UsageError("link not connected yet: no telemetry")

        def judged_done() -> bool:
            if done is None or self.silent or not done():  # silent: its state is not heard
                return False
            self._count["judged_by_state"] += 1
            return True

        for _ in range(self.retries + 1):
            if judged_done():
                return
            knob = None if self.silent else self._knob(name, arg)
            result: int | None = None
            if self.silent or (knob is not None and knob.what == "drop_command"):
                fate: Fate = "lost"
            elif knob is not None and knob.what == "refuse":
                result, fate = knob.result, "refused"
            else:
                result = do()
                fate = "unanswered" if result is None else "accepted"
                if result is not None and result != MAV_RESULT_ACCEPTED:
                    fate = "refused"
                if knob is not None and knob.what == "drop_ack":
                    fate, result = "ack_lost", None
            self.commands.append(SentCommand(loop.time(), name, arg, fate, result))
            if result is not None:
                await asyncio.sleep(self.ack_delay_s)
                if result == MAV_RESULT_ACCEPTED:
                    return
                if judged_done():
                    return
                raise CommandRejected(mav, result, RESULT_NAMES.get(result, str(result)), self.peer)
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(self.ack_timeout_s):
                    while done is None or self.silent or not done():
                        self._sample.clear()
                        await self._sample.wait()
            if judged_done():
                return
        raise WaitTimeout(
            f"{what or 'COMMAND_ACK for ' + mav} from {self.peer} "
            f"({self.retries + 1} attempts, {self.ack_timeout_s:g} s each)"
        )
