"""Which telemetry a link believes: its autopilot's sysid, component and address, a sane clock,
finite numbers. Pure logic (no I/O): messages in, accept or a drop reason out, counted.

Anyone who can reach the link's UDP port can send MAVLink with the vehicle's sysid. Without
MAVLink 2 signing (``--signing-key``) the gate is what stands between such a packet and the
control loop:

- address: once locked (the first autopilot HEARTBEAT on udpin, the configured address on
  udpout), datagrams from any other address are dropped before they are decoded, so they
  cannot disturb the parser either; the reply address never moves;
- sysid *and* component: only the autopilot component that sent the locking HEARTBEAT;
- numbers: a NaN or infinity in a field the companion uses drops the message;
- clock: ``time_boot_ms`` must continue the vehicle's timeline. A sample more than
  ``max_jump_s`` (plus the local time elapsed since the last sample) ahead is bad data; one
  more than ``reorder_s`` behind is dropped too. Only ``confirm`` consecutive samples that agree
  with each other on a new timeline move the gate there: backwards, that is a reboot; forwards,
  a clock resync (after a long outage of an accelerated emulator). One packet stamped 4e9 ms
  is dropped and forgotten as soon as the real stream goes on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

DROP_REASONS = (
    "foreign",  # another sysid
    "foreign_component",  # our autopilot's sysid, another component
    "foreign_address",  # a datagram from another address than the autopilot's
    "non_finite",  # NaN or infinity in a field the companion uses
    "time_future",  # time_boot_ms far ahead of the vehicle's timeline
    "time_backwards",  # time_boot_ms behind it (a reboot until confirmed)
)

# float fields the companion reads, per message (other floats are ignored: PX4 sends NaN in
# fields it does not fill, e.g. HOME_POSITION.q)
CHECKED_FLOATS: dict[str, tuple[str, ...]] = {
    "LOCAL_POSITION_NED": ("x", "y", "z", "vx", "vy", "vz"),
    "PARAM_VALUE": ("param_value",),
    "ATTITUDE": ("roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed"),
}

Address = tuple[str, int]


def address_of(source: object) -> Address | None:
    """(host, port) of a datagram source (IPv4 or IPv6 tuple), None for streams."""
    if isinstance(source, tuple) and len(source) >= 2:
        return (str(source[0]), int(source[1]))
    return None


@dataclass(frozen=True, slots=True)
class ClockJump:
    """The vehicle clock moved to a new timeline (confirmed): a reboot, or a forward resync."""

    kind: Literal["reboot", "forward"]
    from_s: float
    to_s: float


class TelemetryGate:
    """Accept or drop each message of one link; ``counts`` holds the drops by reason."""

    def __init__(
        self, *, max_jump_s: float = 2.0, reorder_s: float = 0.5, confirm: int = 3
    ) -> None:
        self.max_jump_s = max_jump_s
        self.reorder_s = reorder_s
        self.confirm = confirm
        self.counts: dict[str, int] = dict.fromkeys(DROP_REASONS, 0)
        self.counts.update(reboots=0, clock_resyncs=0)
        self.target: tuple[int, int] | None = None
        self.address: Address | None = None
        self._t: float | None = None  # last accepted vehicle time [s]
        self._t_mono = 0.0  # local monotonic time it was accepted at [s]
        self._cand: list[float] | None = None  # candidate timeline: [t, mono, n]

    def expect_address(self, address: Address | None) -> None:
        """Only datagrams from ``address`` count (udpout: set before any traffic)."""
        self.address = address

    def lock(self, target: tuple[int, int], source: object) -> None:
        """Our autopilot is (sysid, compid) ``target``, at the datagram ``source`` (if any)."""
        self.target = target
        if self.address is None:
            self.address = address_of(source)

    def admit_source(self, source: object) -> bool:
        """False (counted) for a datagram from another address than the locked one."""
        addr = address_of(source)
        if self.address is None or addr is None or addr == self.address:
            return True
        self.counts["foreign_address"] += 1
        return False

    def admit(self, msg: Any, mono_s: float) -> tuple[bool, ClockJump | None]:
        """Whether to believe ``msg`` (a pymavlink message from a locked link), and the clock
        jump it confirmed, if any. ``mono_s``: local monotonic time of reception [s]."""
        assert self.target is not None, "lock() first"
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src != self.target:
            self.counts["foreign" if src[0] != self.target[0] else "foreign_component"] += 1
            return False, None
        kind = msg.get_type()
        bytewise_int = kind == "PARAM_VALUE" and getattr(msg, "param_type", 0) in range(1, 7)
        for name in () if bytewise_int else CHECKED_FLOATS.get(kind, ()):  # PX4: -1 is a NaN
            value = getattr(msg, name, None)
            if not isinstance(value, int | float) or not math.isfinite(value):
                self.counts["non_finite"] += 1
                return False, None
        ms = getattr(msg, "time_boot_ms", None)
        if ms is None:
            return True, None
        if not isinstance(ms, int) or isinstance(ms, bool):
            self.counts["non_finite"] += 1
            return False, None
        return self._clock(ms / 1000.0, mono_s)

    def _clock(self, t: float, mono: float) -> tuple[bool, ClockJump | None]:
        if self._t is None:
            self._t, self._t_mono = t, mono
            return True, None
        if self._in_window(t, self._t, self._t_mono, mono):
            self._cand = None
            if t > self._t:
                self._t, self._t_mono = t, mono
            return True, None
        reason = "time_future" if t > self._t else "time_backwards"
        cand = self._cand
        if cand is not None and self._in_window(t, cand[0], cand[1], mono):
            cand[0], cand[1], cand[2] = max(cand[0], t), mono, cand[2] + 1
        else:
            cand = self._cand = [t, mono, 1.0]
        if cand[2] < self.confirm:
            self.counts[reason] += 1
            return False, None
        jump = ClockJump("reboot" if t < self._t else "forward", self._t, t)
        self.counts["reboots" if jump.kind == "reboot" else "clock_resyncs"] += 1
        self._t, self._t_mono, self._cand = t, mono, None
        return True, jump

    def _in_window(self, t: float, t_ref: float, mono_ref: float, mono: float) -> bool:
        upper = t_ref + self.max_jump_s + max(0.0, mono - mono_ref)
        return t_ref - self.reorder_s <= t <= upper
