"""Fixtures for every test: pymavlink's process-wide dialect stays MAVLink 2 / ardupilotmega.

mavutil picks its dialect when it is first imported (MAVLINK20 decides the wire version) and
changes it when it reads a log of another version; a test that reads a tlog must not change the
constants the next test's MAVLink client encodes with.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

os.environ.setdefault("MAVLINK20", "1")

import pytest  # noqa: E402
from pymavlink import mavutil  # noqa: E402


@pytest.fixture(autouse=True)
def _pymavlink_dialect() -> Iterator[None]:
    saved, name = mavutil.mavlink, mavutil.current_dialect
    yield
    mavutil.mavlink, mavutil.current_dialect = saved, name


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Real firmware flies one flight at a time: every ``sitl`` test goes to one xdist worker
    (their instances have fixed ports, and each runs in real time, not in lockstep), while the
    lockstep flights, whose verdicts do not depend on the machine's load, run beside them."""
    for item in items:
        if item.get_closest_marker("sitl") is not None:
            item.add_marker(pytest.mark.xdist_group("sitl"))
