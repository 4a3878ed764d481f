"""`iapf signing-key --out FILE`: write a new random MAVLink 2 signing key (mode 0600)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from companion.errors import UsageError


def register(sub: Any) -> None:
    p = sub.add_parser(
        "signing-key",
        help="write a new MAVLink 2 signing key",
        description=(
            "Write 32 random bytes as 64 hex digits to FILE (created with mode 0600, never "
            "overwritten), for `iapf companion --signing-key FILE` and the emulator's "
            "--signing-key; see docs/security-mavlink.md."
        ),
    )
    p.add_argument("--out", required=True, type=Path, metavar="FILE", help="key file to create")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from companion.mavlink.signing import write_new_key

    try:
        write_new_key(args.out)
    except UsageError as exc:
        print(f"iapf signing-key: {exc}", file=sys.stderr)
        return 2
    print(f"{args.out}: new MAVLink 2 signing key (keep it secret; mode 0600)")
    return 0
