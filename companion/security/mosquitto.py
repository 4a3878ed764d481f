"""Broker-side files for a mission: mosquitto password file, per-vehicle ACL, configuration.

Each vehicle gets its own broker user (its id) that may publish only its own topics
(``iapf/<mission>/<id>/state`` and ``.../status``, its last-will included) and read the
swarm's; the ``operator`` user alone may publish ``iapf/<mission>/cmd``. Passwords are random
and stored hashed as mosquitto 2 does (``$7$``: PBKDF2-SHA512, 101 iterations, 12-byte salt);
each user's clear ``USER:PASSWORD`` goes into its own 0600 file for ``--broker-credentials``.
"""

from __future__ import annotations

import base64
import hashlib
import os
from collections.abc import Callable, Iterable
from pathlib import Path

from companion.security.keys import OPERATOR
from companion.swarm.topics import Topics

PBKDF2_ITERATIONS = 101  # mosquitto_passwd's default


def mosquitto_hash(password: str, salt: bytes) -> str:
    """A password hash as mosquitto_passwd (2.x) writes it."""
    dk = hashlib.pbkdf2_hmac("sha512", password.encode(), salt, PBKDF2_ITERATIONS)
    b64 = base64.b64encode
    return f"$7${PBKDF2_ITERATIONS}${b64(salt).decode()}${b64(dk).decode()}"


def acl_text(mission: str, ids: Iterable[str]) -> str:
    t = Topics(mission)
    lines = [f"# iapf swarm ACL for mission {mission}: a vehicle publishes only its own topics"]
    for vid in ids:
        lines += [
            "",
            f"user {vid}",
            f"topic write {t.state(vid)}",
            f"topic write {t.status(vid)}",
            f"topic read {t.prefix}/#",
        ]
    lines += ["", f"user {OPERATOR}", f"topic readwrite {t.cmd}", f"topic read {t.prefix}/#"]
    return "\n".join(lines) + "\n"


def conf_text(folder: Path, port: int, cert: Path | None, cert_key: Path | None) -> str:
    lines = [
        "# mosquitto 2.x configuration written by `iapf security mosquitto`",
        "per_listener_settings false",
        f"listener {port}",
        "allow_anonymous false",
        f"password_file {(folder / 'passwords').resolve()}",
        f"acl_file {(folder / 'acl').resolve()}",
        "persistence false",
    ]
    if cert is not None and cert_key is not None:
        lines += [f"certfile {cert.resolve()}", f"keyfile {cert_key.resolve()}",
                  "tls_version tlsv1.2"]  # fmt: skip
    return "\n".join(lines) + "\n"


def write_mosquitto_files(
    mission: str,
    ids: Iterable[str],
    folder: Path,
    *,
    port: int,
    cert: Path | None,
    cert_key: Path | None,
    token: Callable[[int], str],
) -> dict[str, Path]:
    """Write passwords, acl, mosquitto.conf and credentials/<id> into ``folder``."""
    ids = list(ids)
    users = [*ids, OPERATOR]
    creds = folder / "credentials"
    creds.mkdir(parents=True, exist_ok=True, mode=0o700)
    hashes = []
    out: dict[str, Path] = {}
    for user in users:
        password = token(18)
        hashes.append(f"{user}:{mosquitto_hash(password, os.urandom(12))}")
        path = creds / user
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(f"{user}:{password}\n")
        out[f"credentials/{user}"] = path
    pw = folder / "passwords"
    fd = os.open(pw, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write("\n".join(hashes) + "\n")
    (folder / "acl").write_text(acl_text(mission, ids))
    (folder / "mosquitto.conf").write_text(conf_text(folder, port, cert, cert_key))
    return {"passwords": pw, "acl": folder / "acl", "conf": folder / "mosquitto.conf", **out}
