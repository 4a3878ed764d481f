"""The GPS's own accuracy estimate, from the emulator's GPS_RAW_INT through the pymavlink link
to the start check: a vehicle whose receiver reports a 2 m wander is not refused for being
3.2 m off its start, and one booted on another vehicle's start still is."""

from __future__ import annotations

import math
from collections.abc import AsyncIterator

import numpy as np
import pytest

from companion.fly.clocks import ClockOffsets
from companion.fly.swarm_view import START_H_ACC_FACTOR, SwarmView
from companion.mavlink.link import MavlinkLink
from companion.mavlink.url import parse_link_url
from tests.companion.test_swarm_view import MISSION
from tests.support import one_emulator, wait_until


@pytest.fixture
async def drifting(request: pytest.FixtureRequest) -> AsyncIterator[int]:
    """One emulated vehicle (autopilot ``request.param[0]``, pos drift ``request.param[1]`` m)."""
    autopilot, drift = request.param
    async with one_emulator(
        "--autopilot", autopilot, "--speedup", "5", "--lockstep", "--boot-s", "1",
        "--ekf-origin-s", "1", "--pos-drift-m", str(drift),
    ) as base:  # fmt: skip
        yield base


@pytest.mark.parametrize(
    "drifting", [("px4", 0.0), ("px4", 2.0), ("ardupilot", 2.0)], indirect=True
)  # fmt: skip
async def test_the_link_reports_the_receivers_horizontal_accuracy(
    drifting: int, request: pytest.FixtureRequest
) -> None:
    drift = request.node.callspec.params["drifting"][1]
    async with MavlinkLink(parse_link_url(f"udpin://127.0.0.1:{drifting}"), name="t") as link:
        await link.wait_connected(20.0)

        def reported() -> bool:
            st = link.status()
            return st is not None and st.h_acc_m is not None

        await wait_until(reported, 20.0, "GPS_RAW_INT h_acc on the link")
        st = link.status()
        assert st is not None and st.h_acc_m is not None
        assert st.h_acc_m == pytest.approx(math.hypot(0.5, drift), abs=0.002)


def test_the_start_check_widens_by_the_reported_accuracy_only() -> None:
    v = SwarmView(MISSION, "F1", digest="d", sources={"L", "F2"}, clocks=ClockOffsets(),
                  lost_grace_s=2.0, neighbour_max_age_s=1.0)  # fmt: skip
    start = np.asarray(MISSION.vehicles[1].start_m, dtype=float)
    off = start + np.array([3.2, 0.0, 0.0])
    error = v.preflight(off, 0.0, False, {})
    assert error is not None and "tolerances.start_m 3 m)" in error
    assert v.preflight(off, 0.0, False, {}, h_acc_m=2.06) is None
    # on F2's start (8 m away) with a receiver good to 0.5 m: still refused, and it says why
    on_f2 = np.asarray(MISSION.vehicles[2].start_m, dtype=float)
    error = v.preflight(on_f2, 0.0, False, {}, h_acc_m=0.5)
    assert error is not None and "8.0 m from its start" in error
    assert f"3 m + {START_H_ACC_FACTOR:g} x the GPS's 0.5 m accuracy" in error
    assert v.preflight(off, 0.0, True, {}) is None, "a pilot armed it: not ours to refuse"
