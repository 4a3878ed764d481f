"""Fixtures for the tests that fly real firmware: found through the variables a user would set.

IAPF_ARDUCOPTER_SITL: a folder holding ``arducopter`` and ``copter.parm`` (or the binary).
IAPF_PX4_SITL: a PX4 build folder holding ``bin/px4`` and ``etc/``.
Unset, the tests that need one skip and say which variable to set; set to something that is not
a firmware build, they fail (a CI that meant to fly must not pass by skipping).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from companion.errors import UsageError
from companion.fly import sitl

ROOT = Path(__file__).resolve().parents[2]

WHAT = {
    "arducopter": "a folder with the ArduCopter SITL binary `arducopter` and `copter.parm`",
    "px4": "a PX4 SITL build folder (bin/px4 and etc/, SIH airframe 10040)",
}


def firmware(kind: sitl.SimKind) -> sitl.Firmware:
    var = sitl.ENV_VARS[kind]
    if not os.environ.get(var, "").strip():
        pytest.skip(f"{var} is not set: point it at {WHAT[kind]} to fly real firmware")
    try:
        return sitl.find_firmware(kind, None)
    except UsageError as exc:
        pytest.fail(str(exc))


@pytest.fixture
def arducopter() -> sitl.Firmware:
    return firmware("arducopter")


@pytest.fixture
def px4() -> sitl.Firmware:
    return firmware("px4")


def processes_under(folder: Path) -> list[str]:
    """Live processes whose working directory is inside ``folder`` (each SITL instance runs in
    its own instance folder), as 'pid cmdline'."""
    found = []
    root = folder.resolve()
    for proc in Path("/proc").glob("[0-9]*"):
        try:
            cwd = (proc / "cwd").resolve(strict=True)
            state = (proc / "stat").read_text().rsplit(")", 1)[1].split()[0]
            cmd = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if state != "Z" and cwd.is_relative_to(root):
            found.append(f"{proc.name} {cmd.strip()}")
    return found


#: PX4 SIH's own words when its simulated sensors stop. Seen on the 2-core test machine under
#: load, in one instance of three in about a third of the PX4 flights, just after arming
#: ("BARO #0 failed: TIMEOUT", then "Failsafe: blind land"); PX4 runs its threads SCHED_FIFO
#: there, so it is not the CPU share, and the cause inside PX4 was not established. The flight
#: then says nothing about the companions: a test flies it once more.
SIMULATOR_FAILURES = ("BARO #0 failed:  TIMEOUT", "No valid data from Baro")


def simulator_failure(run_dir: Path) -> str | None:
    """The first SITL instance of ``run_dir`` whose simulated sensors failed, and how."""
    for log in sorted((run_dir / "sitl").glob("i*/sitl.log")):
        text = log.read_text(errors="replace")
        for words in SIMULATOR_FAILURES:
            if words in text:
                return f"{log}: {words!r}"
    return None
