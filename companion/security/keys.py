"""Ed25519 keys of a swarm: one private key per vehicle and the operator, one swarm key file.

A key folder written by ``generate`` (``iapf security keys MISSION --out DIR``)::

    DIR/<vehicle>.key    a vehicle's private key (PKCS#8 PEM, mode 0600): only on that vehicle
    DIR/operator.key     the operator's private key: only on the operator's machine
    DIR/swarm.keys       every public key by id, one line each, like an SSH known_hosts file:
                         ``<id> ed25519 <base64 of the 32-byte raw public key>``

The swarm key file is public; every companion and operator tool holds the same copy.
"""

from __future__ import annotations

import base64
import binascii
import os
import re
from collections.abc import Iterable, Mapping
from pathlib import Path

from cryptography.exceptions import UnsupportedAlgorithm
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from companion.errors import UsageError

OPERATOR = "operator"  # the key id that signs swarm commands (not a vehicle id)
SWARM_KEYS = "swarm.keys"
_ID = re.compile(r"^[A-Za-z0-9_-]{1,32}$")
_MAX_KEYS_FILE = 1 << 20


def private_key_path(folder: Path, key_id: str) -> Path:
    return folder / f"{key_id}.key"


def generate(ids: Iterable[str], folder: Path, *, mission: str = "") -> dict[str, Path]:
    """Write a private key for each of ``ids`` and the operator, and the swarm key file, into
    ``folder`` (created 0700). Refuses to overwrite an existing key. Returns the paths by id."""
    ids = list(ids)
    if OPERATOR in ids:
        raise UsageError(f"vehicle id {OPERATOR!r} is reserved for the operator's key")
    every = [*ids, OPERATOR]
    folder.mkdir(parents=True, exist_ok=True, mode=0o700)
    existing = [p for i in every if (p := private_key_path(folder, i)).exists()]
    if existing or (folder / SWARM_KEYS).exists():
        what = existing[0] if existing else folder / SWARM_KEYS
        raise UsageError(f"{what}: already exists (keys are never overwritten)")
    publics: dict[str, Ed25519PublicKey] = {}
    out: dict[str, Path] = {}
    for key_id in every:
        key = Ed25519PrivateKey.generate()
        path = private_key_path(folder, key_id)
        pem = key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "wb") as f:
            f.write(pem)
        publics[key_id] = key.public_key()
        out[key_id] = path
    write_swarm_keys(folder / SWARM_KEYS, publics, mission=mission)
    out["swarm"] = folder / SWARM_KEYS
    return out


def raw_public(key: Ed25519PublicKey) -> bytes:
    return key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


def write_swarm_keys(path: Path, keys: Mapping[str, Ed25519PublicKey], *, mission: str) -> None:
    lines = [f"# iapf swarm keys{' for mission ' + mission if mission else ''}: <id> ed25519 <key>"]
    for key_id, key in keys.items():
        lines.append(f"{key_id} ed25519 {base64.b64encode(raw_public(key)).decode()}")
    path.write_text("\n".join(lines) + "\n")


def load_private_key(path: Path) -> Ed25519PrivateKey:
    """An Ed25519 private key from a PEM file that only its owner can read (as ssh demands)."""
    try:
        mode = path.stat().st_mode
        data = path.read_bytes()[:_MAX_KEYS_FILE]
    except OSError as exc:
        raise UsageError(f"{path}: cannot read the key ({exc.strerror})") from None
    if mode & 0o077:
        raise UsageError(
            f"{path}: private key readable by others (mode {mode & 0o777:o}); chmod 600 it"
        )
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError, UnsupportedAlgorithm):
        raise UsageError(f"{path}: expected an unencrypted PEM Ed25519 private key") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise UsageError(f"{path}: expected an Ed25519 key (got {type(key).__name__})")
    return key


def load_swarm_keys(path: Path) -> dict[str, Ed25519PublicKey]:
    """The public keys by id in a swarm key file; a bad line is an error naming it."""
    try:
        text = path.read_bytes()[:_MAX_KEYS_FILE].decode("utf-8")
    except OSError as exc:
        raise UsageError(f"{path}: cannot read the swarm key file ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise UsageError(f"{path}: expected a text file of '<id> ed25519 <key>' lines") from None
    keys: dict[str, Ed25519PublicKey] = {}
    for n, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        where = f"{path}:{n}"
        if len(parts) != 3 or parts[1] != "ed25519" or not _ID.match(parts[0]):
            raise UsageError(f"{where}: expected '<id> ed25519 <base64 key>'")
        try:
            raw = base64.b64decode(parts[2], validate=True)
            key = Ed25519PublicKey.from_public_bytes(raw)
        except (binascii.Error, ValueError):
            raise UsageError(
                f"{where}: {parts[0]}: expected a base64 32-byte Ed25519 key"
            ) from None
        if parts[0] in keys:
            raise UsageError(f"{where}: {parts[0]} appears twice")
        keys[parts[0]] = key
    if not keys:
        raise UsageError(f"{path}: no keys in it")
    return keys
