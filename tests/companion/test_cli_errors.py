"""Bad input to `iapf companion` / `iapf run`: one clear line, exit 2, no traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DEMO = str(ROOT / "missions" / "demo.yaml")


def iapf(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "companion", *args],
        capture_output=True, text=True, cwd=ROOT, timeout=60,
    )  # fmt: skip


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--vehicle", "F9", "--connect", "udpin://127.0.0.1:14540"], "'F9': not in mission"),
        (["--vehicle", "L", "--connect", "udp://:14540"], "connection URL 'udp://:14540'"),
        (
            ["--vehicle", "L", "--connect", "udpin://127.0.0.1:14540", "--broker", "localhost"],
            "broker URL 'localhost'",
        ),  # fmt: skip
    ],
)
def test_companion_bad_arguments(args: list[str], needle: str) -> None:
    full = ["companion", "--mission", DEMO, *args, "--insecure"]
    if "--broker" not in args:
        full += ["--broker", "mqtt://127.0.0.1:1883"]
    r = iapf(*full)
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_companion_refuses_an_unsigned_bus_unless_told(tmp_path: Path) -> None:
    base = ["companion", "--mission", DEMO, "--vehicle", "F1",
            "--connect", "udpin://127.0.0.1:14540", "--broker", "mqtt://127.0.0.1:1883"]  # fmt: skip
    r = iapf(*base)
    assert r.returncode == 2 and "--insecure" in r.stderr and "--keys" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert iapf("security", "keys", DEMO, "--out", str(tmp_path / "k")).returncode == 0
    r = iapf(*base, "--key", str(tmp_path / "k" / "L.key"),
             "--swarm-keys", str(tmp_path / "k" / "swarm.keys"))  # fmt: skip
    assert r.returncode == 2 and "not F1's key" in r.stderr
    (tmp_path / "k" / "F1.key").chmod(0o644)
    r = iapf(*base, "--keys", str(tmp_path / "k"))
    assert r.returncode == 2 and "readable by others" in r.stderr
    r = iapf("security", "keys", DEMO, "--out", str(tmp_path / "k"))
    assert r.returncode == 2 and "already exists" in r.stderr, "keys are never overwritten"
    r = iapf(*base, "--insecure", "--broker", "mqtt://op:hunter2@127.0.0.1")
    assert r.returncode == 2 and "broker URL" in r.stderr and "hunter2" not in r.stderr


def test_companion_bad_mission_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("schema_version: 1\nname: x\n")
    r = iapf("companion", "--mission", str(bad), "--vehicle", "L", "--insecure",
             "--connect", "udpin://127.0.0.1:14540", "--broker", "mqtt://127.0.0.1:1883")  # fmt: skip
    assert r.returncode == 2
    assert str(bad) in r.stderr and "Traceback" not in r.stderr


def test_run_bad_input() -> None:
    r = iapf("run", DEMO, "--link", "mavsdk", "--autopilot", "ardupilot")
    assert r.returncode == 2 and "PX4 only" in r.stderr
    r = iapf("run", DEMO, "--broker", "nope")
    assert r.returncode == 2 and "broker URL 'nope'" in r.stderr
