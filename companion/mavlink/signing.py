"""MAVLink 2 signing: a 32-byte secret in a file, applied to a pymavlink codec (no I/O but files).

The key file holds the secret as 64 hex digits (what ``iapf``'s key generator writes, mode 0600)
or as 32 raw bytes. Signing follows the MAVLink spec: every outgoing frame carries a link id,
a 48-bit timestamp in 10 us units since 2015-01-01 00:00 UTC (pymavlink adds one per frame so it
never repeats) and a SHA-256 based signature; incoming frames must be signed with the same key
and carry a timestamp newer than the last one of their (link id, sysid, compid) stream, else
pymavlink rejects them (counted). Unsigned frames are refused, except those in ``accept_unsigned``.
"""

from __future__ import annotations

import binascii
import os
import secrets
from collections.abc import Collection
from pathlib import Path
from typing import Any

from companion.errors import UsageError

KEY_BYTES = 32
EPOCH_2015_UNIX_S = 1_420_070_400  # 2015-01-01 00:00:00 UTC, the MAVLink signing epoch


def signing_timestamp(unix_s: float) -> int:
    """MAVLink signing timestamp [10 us since 2015-01-01] of a UNIX time [s]."""
    return max(0, int((unix_s - EPOCH_2015_UNIX_S) * 100_000))


def load_key(path: Path) -> bytes:
    """The 32-byte secret in ``path``; UsageError naming the file and the expected form."""
    try:
        with path.open("rb") as f:
            data = f.read(256)
    except OSError as exc:
        raise UsageError(f"--signing-key {path}: cannot read ({exc.strerror})") from None
    if len(data) == KEY_BYTES:
        return data
    text = data.strip()
    try:
        key = binascii.unhexlify(text)
    except (binascii.Error, ValueError):
        key = b""
    if len(key) != KEY_BYTES:
        raise UsageError(
            f"--signing-key {path}: expected {KEY_BYTES} bytes, or {2 * KEY_BYTES} hex digits "
            "(write one with `iapf signing-key --out FILE`)"
        )
    return key


def write_new_key(path: Path) -> None:
    """Write a fresh random key as hex to ``path`` (mode 0600); refuse to overwrite a file."""
    key = secrets.token_bytes(KEY_BYTES)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise UsageError(
            f"--out {path}: exists (remove it first; keys are never overwritten)"
        ) from None
    except OSError as exc:
        raise UsageError(f"--out {path}: cannot create ({exc.strerror})") from None
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")


def enable_signing(
    mav: Any, key: bytes, *, link_id: int, unix_s: float, accept_unsigned: Collection[int] = ()
) -> None:
    """Sign what ``mav`` (a pymavlink MAVLink) encodes, and refuse unsigned or badly signed
    frames it decodes (except message ids in ``accept_unsigned``)."""
    if len(key) != KEY_BYTES:
        raise ValueError(f"a MAVLink signing key has {KEY_BYTES} bytes (got {len(key)})")
    allowed = frozenset(accept_unsigned)
    mav.signing.secret_key = bytes(key)
    mav.signing.link_id = link_id & 0xFF
    mav.signing.timestamp = signing_timestamp(unix_s)
    mav.signing.sign_outgoing = True
    mav.signing.allow_unsigned_callback = lambda _mav, msg_id: msg_id in allowed
