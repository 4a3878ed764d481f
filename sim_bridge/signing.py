"""MAVLink 2 signing in the emulator, as a provisioned PX4 or ArduPilot does it (pure logic).

Once a vehicle has a key (``--signing-key``, or a SETUP_SIGNING message), it signs every frame
it sends (link id 0, timestamps in 10 us since 2015-01-01, one more per frame) and refuses every
frame that is unsigned, signed with another key or replayed (an old timestamp for its stream),
except the few message ids the firmware still accepts unsigned: RADIO_STATUS (and RADIO on
ArduPilot), which radios inject without a key. Refused frames are counted, never acted on.

SETUP_SIGNING is accepted while the vehicle has no key (the first provisioning over its link),
and afterwards only signed with the current key (the old key's owner may change it); an
all-zero key with a zero timestamp turns signing off, as the MAVLink spec says.
"""

from __future__ import annotations

import time
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

EPOCH_2015_UNIX_S = 1_420_070_400
ACCEPT_UNSIGNED = {
    "px4": frozenset({mav.MAVLINK_MSG_ID_RADIO_STATUS}),
    "ardupilot": frozenset({mav.MAVLINK_MSG_ID_RADIO_STATUS, mav.MAVLINK_MSG_ID_RADIO}),
}


def timestamp_now(unix_s: float) -> int:
    return max(0, int((unix_s - EPOCH_2015_UNIX_S) * 100_000))


class VehicleSigning:
    """One vehicle's signing state, applied to its encoder and to its per-peer parsers."""

    def __init__(self, autopilot: str, key: bytes | None) -> None:
        self.accept_unsigned = ACCEPT_UNSIGNED[autopilot]
        self.key = key
        self.timestamp = timestamp_now(time.time())
        self._codecs: list[Any] = []

    @property
    def active(self) -> bool:
        return self.key is not None

    def attach(self, codec: Any) -> None:
        """Keep ``codec`` (a pymavlink MAVLink) in step with this vehicle's key."""
        self._codecs.append(codec)
        self._apply(codec)

    def detach(self, codec: Any) -> None:
        if codec in self._codecs:
            self._codecs.remove(codec)

    def _apply(self, codec: Any) -> None:
        sig = codec.signing
        if self.key is None:
            sig.secret_key = None
            sig.sign_outgoing = False
            sig.allow_unsigned_callback = None
            return
        allowed = self.accept_unsigned
        sig.secret_key = self.key
        sig.link_id = 0
        sig.timestamp = max(sig.timestamp, self.timestamp)
        sig.sign_outgoing = True
        sig.allow_unsigned_callback = lambda _codec, msg_id: msg_id in allowed

    def setup(self, msg: Any) -> bool:
        """Act on a SETUP_SIGNING that reached the vehicle; False when it is refused."""
        if self.active and not getattr(msg, "_signed", False):
            return False  # unreachable through a parser with the key; kept as a guard
        key = bytes(msg.secret_key)
        if not any(key) and msg.initial_timestamp == 0:
            self.key = None
        else:
            self.key = key
            self.timestamp = max(int(msg.initial_timestamp), self.timestamp)
        for codec in self._codecs:
            self._apply(codec)
        return True
