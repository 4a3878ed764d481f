"""The mission digest every companion publishes, so the swarm arms only on one mission."""

from __future__ import annotations

import hashlib

from companion.mission.schema import Mission

DIGEST_HEX = 16  # 64 bits: a chance mismatch passing is 2^-64; short enough to read aloud


def mission_digest(mission: Mission) -> str:
    """The first 16 hex digits of the SHA-256 of the parsed mission's canonical JSON.

    The parsed mission, not the file's bytes: two files that fly the same (comments, key
    order, line endings, ``5`` for ``5.0``, a description) agree, and any value that changes
    the flight (a start, a gain, a tolerance, a generated obstacle) makes them differ. The
    description is left out: it flies nothing.
    """
    canonical = mission.model_dump_json(exclude={"description"}).encode()
    return hashlib.sha256(canonical).hexdigest()[:DIGEST_HEX]
