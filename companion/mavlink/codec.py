"""MAVLink 2 codec over pymavlink: bytes in -> messages out, messages in -> bytes out; no I/O."""

from __future__ import annotations

from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as mavlink
from pymavlink.dialects.v20.ardupilotmega import MAVLink_message as MAVLinkMessage

__all__ = ["CodecCounters", "MAVLinkMessage", "MavCodec"]


@dataclass(slots=True)
class CodecCounters:
    """What the codec has seen: good messages, and bytes it had to drop."""

    received: int = 0
    bad_frames: int = 0
    sent: int = 0
    by_type: dict[str, int] = field(default_factory=dict)


class MavCodec:
    """One MAVLink 2 parser/encoder for one peer.

    ``decode`` accepts any chunk of bytes (a datagram, a piece of a stream) and returns the
    complete, CRC-valid messages in it; garbage, truncated frames and bad CRCs are counted in
    ``counters.bad_frames`` and dropped. ``encode`` stamps our system/component id and sequence.
    """

    def __init__(self, system_id: int, component_id: int) -> None:
        self._mav = mavlink.MAVLink(None, system_id, component_id)
        self._mav.robust_parsing = True
        self.counters = CodecCounters()

    @property
    def mav(self) -> mavlink.MAVLink:
        """The pymavlink object, for its ``*_encode`` message constructors."""
        return self._mav

    def decode(self, data: bytes, *, datagram: bool = False) -> list[MAVLinkMessage]:
        """The messages in ``data``. ``datagram``: ``data`` is one whole UDP datagram, which
        holds whole frames only, so a partial frame left at its end is garbage (counted) and
        must not swallow the start of the next datagram (from whoever sends it)."""
        try:
            parsed = self._mav.parse_buffer(data)
        except Exception:  # pymavlink raises bare MAVError/struct.error on some garbage
            self.counters.bad_frames += 1
            self._reset()
            return []
        finally:
            if datagram and self._mav.buf_len() > 0:
                self.counters.bad_frames += 1
                self._reset()
        out: list[MAVLinkMessage] = []
        for msg in parsed or ():
            kind = msg.get_type()
            if kind in ("BAD_DATA", "UNKNOWN"):
                self.counters.bad_frames += 1
                continue
            self.counters.received += 1
            self.counters.by_type[kind] = self.counters.by_type.get(kind, 0) + 1
            out.append(msg)
        return out

    def enable_signing(self, key: bytes, *, link_id: int, unix_s: float) -> None:
        """MAVLink 2 signing with ``key``: outgoing frames signed, unsigned ones refused."""
        from companion.mavlink.signing import enable_signing

        enable_signing(self._mav, key, link_id=link_id, unix_s=unix_s)

    def signing_counts(self) -> dict[str, int]:
        """Frames refused for their signature: wrong or replayed (``bad_signature``), and all
        refused ones, unsigned included (``signature_rejected``); empty without signing."""
        sig = self._mav.signing
        if sig.secret_key is None:
            return {}
        return {"bad_signature": sig.badsig_count, "signature_rejected": sig.reject_count}

    def _reset(self) -> None:
        """Forget a partial frame (pymavlink keeps it to complete it with the next bytes)."""
        mav = self._mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False

    def encode(self, msg: MAVLinkMessage) -> bytes:
        buf: bytes = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        self.counters.sent += 1
        return buf
