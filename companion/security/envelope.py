"""Signed swarm messages: Ed25519 over topic + body, with per-sender sequence numbers (pure).

Wire form of a signed message (docs/security.md)::

    <body JSON> "\\n" <base64 of the 64-byte Ed25519 signature>

The body is the message's usual JSON object (codec.py) with three more fields: ``boot``, the
sender's UNIX time in milliseconds when its process started, ``n``, a counter from 0 within that
boot, and ``will`` true on the MQTT last-will (which the broker may publish long after it was
signed). Its ``id`` (``from`` for commands) names the key. The signature covers
``b"iapf-swarm-v1\\0" + topic + b"\\0" + body``, so a message is bound to its topic (another
mission's or vehicle's topic does not verify) and nothing in it is outside the signature.

A receiver takes the key from the topic, not from the message: a state on ``.../F1/state``
must verify with F1's key, a command with the operator's. It then requires (boot, n) to
grow per topic (the last-will's stream apart): a replayed or reordered message is dropped.
A sender that restarts starts a new, later boot.
"""

from __future__ import annotations

import base64
import binascii
import time
from collections.abc import Mapping
from typing import Any

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from companion.errors import MalformedMessage
from companion.swarm import codec

CONTEXT = b"iapf-swarm-v1\0"
SIG_B64_LEN = 88  # base64 of 64 bytes


def signed_bytes(topic: str, body: bytes) -> bytes:
    return CONTEXT + topic.encode() + b"\0" + body


def split(payload: bytes) -> tuple[bytes, bytes | None]:
    """(body, signature) of a payload; signature None when it carries none."""
    body, sep, sig = payload.rpartition(b"\n")
    if not sep:
        return payload, None
    return body, sig


class Signer:
    """Signs one sender's messages: ``seal(topic, body)`` -> payload."""

    def __init__(self, key_id: str, key: Ed25519PrivateKey, boot_ms: int | None = None) -> None:
        self.key_id = key_id
        self._key = key
        self.boot_ms = int(time.time() * 1000) if boot_ms is None else boot_ms
        self._n = 0

    def seal(self, topic: str, body: Mapping[str, Any], *, will: bool = False) -> bytes:
        stamped = {**body, "boot": self.boot_ms, "n": self._n}
        if will:
            stamped["will"] = True
        self._n += 1
        raw = codec.dumps(stamped)
        sig = self._key.sign(signed_bytes(topic, raw))
        return raw + b"\n" + base64.b64encode(sig)


class Verifier:
    """Checks signed payloads against the swarm's public keys and rejects replays.

    ``open(topic, key_id, payload, kind)`` returns the loaded message object or raises
    ``MalformedMessage`` with reason ``unsigned``, ``bad_signature``, ``unknown_sender`` or
    ``replay`` (or a codec reason). Replay state is kept per topic and stream, bounded by the
    number of topics the caller accepts.
    """

    def __init__(self, keys: Mapping[str, Ed25519PublicKey]) -> None:
        self._keys = dict(keys)
        self._last: dict[tuple[str, bool], tuple[int, int]] = {}

    def knows(self, key_id: str) -> bool:
        return key_id in self._keys

    def open(self, topic: str, key_id: str, payload: bytes, kind: str) -> dict[str, Any]:
        if len(payload) > codec.MAX_PAYLOAD:  # before any work on it
            raise MalformedMessage(f"{len(payload)} bytes", reason="too_large")
        body, sig_b64 = split(payload)
        if sig_b64 is None:
            raise MalformedMessage(f"unsigned message on {topic}", reason="unsigned")
        key = self._keys.get(key_id)
        if key is None:
            raise MalformedMessage(f"no key for {key_id!r}", reason="unknown_sender")
        try:
            if len(sig_b64) != SIG_B64_LEN:
                raise ValueError
            key.verify(base64.b64decode(sig_b64, validate=True), signed_bytes(topic, body))
        except (ValueError, binascii.Error, InvalidSignature):
            raise MalformedMessage(
                f"signature on {topic} is not {key_id}'s", reason="bad_signature"
            ) from None
        obj = codec.load(body, kind)
        boot, n = obj.get("boot"), obj.get("n")
        if not all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in (boot, n)):
            raise MalformedMessage("boot, n: expected non-negative integers")
        assert isinstance(boot, int) and isinstance(n, int)
        stream = (topic, obj.get("will") is True)
        last = self._last.get(stream)
        if last is not None and (boot, n) <= last:
            raise MalformedMessage(
                f"replay on {topic}: ({boot}, {n}) after ({last[0]}, {last[1]})", reason="replay"
            )
        self._last[stream] = (boot, n)
        return obj


class BusAuth:
    """What a bus client signs with and verifies against: its own signer (None for a receiver
    that only listens, like the `iapf run` live view) and the swarm's public keys."""

    def __init__(self, signer: Signer | None, keys: Mapping[str, Ed25519PublicKey]) -> None:
        self.signer = signer
        self.verifier = Verifier(keys)
