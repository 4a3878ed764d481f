"""The vehicle-link interface the runtime flies through; the pymavlink and MAVSDK backends implement it."""

from __future__ import annotations

from typing import Protocol

from companion.mavlink.flavour import Flavour
from companion.mavlink.mission_protocol import MissionItems
from companion.mavlink.types import Attitude, GeoPoint, GlobalFix, Kinematics, Vec3, VehicleStatus

#: Lockstep goodbye: a TIMESYNC request (tc1 = 0) with this ts1 (docs/emulator.md, Lockstep).
LEAVE_TS1 = -1


class VehicleLink(Protocol):
    """One autopilot, seen from its companion. All vectors are local NED at the EKF origin.

    Commands raise ``CommandRejected`` (with the MAVLink result code) when refused and
    ``WaitTimeout`` (naming what was awaited) when the autopilot does not answer in time.
    """

    @property
    def flavour(self) -> Flavour: ...

    @property
    def peer(self) -> str: ...

    @property
    def sysid(self) -> int: ...

    def status(self) -> VehicleStatus | None: ...

    def kinematics(self) -> Kinematics | None: ...

    def global_fix(self) -> GlobalFix | None: ...

    def attitude(self) -> Attitude | None:
        """The latest ATTITUDE, None until the vehicle has sent one."""
        ...

    def command_delay_s(self) -> float | None:
        """How long after a measurement a setpoint sent on it takes effect (telemetry age +
        both link directions, from TIMESYNC on the vehicle's clock) [s]; None when unknown."""
        ...

    def origin(self) -> GeoPoint | None:
        """The EKF origin (GPS_GLOBAL_ORIGIN), None until the vehicle has sent it."""
        ...

    def unix_minus_boot_s(self) -> float | None:
        """Vehicle UNIX time minus vehicle boot time (from SYSTEM_TIME), None if unknown."""
        ...

    async def next_kinematics(self, timeout_s: float) -> Kinematics:
        """Wait for a LOCAL_POSITION_NED sample newer than the last one returned."""
        ...

    async def get_param(self, name: str) -> float: ...

    async def set_param(self, name: str, value: float) -> None: ...

    async def arm(self) -> None: ...

    async def takeoff(self, alt_rel_m: float) -> None:
        """Arm-and-go sequence of the flavour up to the takeoff command (not the climb)."""
        ...

    async def enter_offboard(self) -> None:
        """Switch to the mode that follows setpoints (PX4 OFFBOARD, ArduCopter GUIDED)."""
        ...

    async def hold(self) -> None: ...

    async def land(self) -> None: ...

    async def rtl(self) -> None:
        """Return to launch (the flavour's RTL mode)."""
        ...

    def send_setpoint(self, vel_ned_m_s: Vec3, acc_ned_m_s2: Vec3) -> None:
        """SET_POSITION_TARGET_LOCAL_NED, frame LOCAL_NED, type_mask 3079 (velocity + accel)."""
        ...

    def answer_step(self, time_boot_s: float) -> None:
        """Lockstep: TIMESYNC (tc1 = 0) stamped with the step at ``time_boot_s`` (vehicle
        time): "this step is answered" to an emulator in lockstep (docs/emulator.md)."""
        ...

    def leave_lockstep(self) -> None:
        """Lockstep: TIMESYNC (tc1 = 0, ts1 = -1), "do not wait for me any more" (a companion
        that ends; docs/emulator.md)."""
        ...

    def counters(self) -> dict[str, int]: ...

    def mission_protocol(self) -> MissionItems | None:
        """The autopilot's mission items (the fence's): the MAVLink mission protocol, or on
        MAVSDK its geofence plugin (fence items only); None on a link without them."""
        ...

    def take_statustexts(self) -> list[tuple[int, str]]:
        """The autopilot's STATUSTEXT messages (severity, text) since the last call."""
        ...
