"""The `iapf` entry point: subcommands are listed and bad usage exits 2."""

from __future__ import annotations

import subprocess
import sys


def test_help_lists_subcommands() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "companion", "--help"], capture_output=True, text=True, check=True
    )
    assert "emulate" in out.stdout


def test_no_subcommand_is_usage_error() -> None:
    out = subprocess.run([sys.executable, "-m", "companion"], capture_output=True, text=True)
    assert out.returncode == 2
