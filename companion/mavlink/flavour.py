"""What differs between PX4 and ArduCopter: mode numbers, mode names, takeoff and streams."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from pymavlink.dialects.v20 import ardupilotmega as mavlink

FlavourName = Literal["px4", "ardupilot"]

_PX4_MAIN = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD", 7: "STAB"}
_PX4_AUTO = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND"}
_ARDU = {0: "STABILIZE", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL", 9: "LAND"}
_ARDU.update({16: "POSHOLD", 17: "BRAKE", 20: "GUIDED_NOGPS"})


@dataclass(frozen=True, slots=True)
class ModeRequest:
    """MAV_CMD_DO_SET_MODE parameters for one mode."""

    name: str
    param1: float
    param2: float
    param3: float


@dataclass(frozen=True, slots=True)
class Flavour:
    """One autopilot family's conventions (DESIGN.md §5)."""

    name: FlavourName

    def mode_name(self, custom_mode: int) -> str:
        if self.name == "px4":
            main = (custom_mode >> 16) & 0xFF
            sub = (custom_mode >> 24) & 0xFF
            base = _PX4_MAIN.get(main, f"MAIN{main}")
            return f"AUTO.{_PX4_AUTO.get(sub, sub)}" if main == 4 else base
        return _ARDU.get(custom_mode, f"MODE{custom_mode}")

    @property
    def offboard(self) -> ModeRequest:
        """The mode in which the autopilot follows our setpoints."""
        if self.name == "px4":
            return ModeRequest("OFFBOARD", 1, 6, 0)
        return ModeRequest("GUIDED", 1, 4, 0)

    @property
    def hold(self) -> ModeRequest:
        """A mode that holds position and altitude with no pilot: PX4 AUTO.LOITER; ArduCopter
        BRAKE (its LOITER follows the throttle stick, and with no RC descends to the ground)."""
        if self.name == "px4":
            return ModeRequest("AUTO.LOITER", 1, 4, 3)
        return ModeRequest("BRAKE", 1, 17, 0)

    @property
    def rtl(self) -> ModeRequest:
        """Return to launch: PX4 AUTO.RTL, ArduCopter RTL."""
        if self.name == "px4":
            return ModeRequest("AUTO.RTL", 1, 4, 5)
        return ModeRequest("RTL", 1, 6, 0)

    @property
    def land(self) -> ModeRequest:
        if self.name == "px4":
            return ModeRequest("AUTO.LAND", 1, 4, 6)
        return ModeRequest("LAND", 1, 9, 0)

    @property
    def needs_mode_before_arm(self) -> bool:
        """ArduCopter takes off from GUIDED only: GUIDED -> arm -> NAV_TAKEOFF."""
        return self.name == "ardupilot"

    @property
    def needs_stream_requests(self) -> bool:
        """ArduPilot streams only what is requested (REQUEST_DATA_STREAM)."""
        return self.name == "ardupilot"


def flavour_from_heartbeat(autopilot: int) -> Flavour | None:
    """The flavour a HEARTBEAT's ``autopilot`` field names, None when it is not an autopilot."""
    if autopilot == mavlink.MAV_AUTOPILOT_PX4:
        return Flavour("px4")
    if autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return Flavour("ardupilot")
    return None
