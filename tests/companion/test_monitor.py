"""`iapf monitor`: the live view and report of a swarm from the bus alone (here the swarm of
an `iapf run` on the emulator, watched from a second process as a field laptop would)."""

from __future__ import annotations

import asyncio
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.companion.test_flight import DEMO, ROOT, finish, start_run
from tests.companion.test_swarm_commands import broker_of, stopped_on_failure


@pytest.mark.timeout(300)
async def test_monitor_reports_the_flight_from_the_bus_alone(tmp_path: Path) -> None:
    flown, watched = tmp_path / "run", tmp_path / "monitor"
    run = await start_run(flown)
    seen = bytearray()
    async with stopped_on_failure(run):
        url = await broker_of(run, seen)
        mon = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "companion", "monitor", "--broker", url, "--mission",
            str(DEMO), "--out", str(watched), "--timeout", "270",
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT, cwd=ROOT,
        )  # fmt: skip
        async with stopped_on_failure(mon):
            rc_run, text_run = await finish(run, 240.0)  # slow on a loaded machine
            rc_mon, text_mon = await finish(mon, 30.0)
    assert rc_run == 0, seen.decode() + text_run
    assert rc_mon == 0, text_mon
    assert f"swarm broker: {url}" in text_mon and "L: go" in text_mon
    by_bus = json.loads((watched / "summary.json").read_text())
    by_logs = json.loads((flown / "summary.json").read_text())
    assert by_bus["producer"] == "iapf monitor" and by_bus["reached"] is True
    assert by_bus["companion_outcome"] == {"L": "success", "F1": "success", "F2": "success"}
    assert by_bus["collisions"] == 0
    check_same_flight(by_bus, by_logs)
    for vid in ("L", "F1", "F2"):
        assert (watched / "vehicles" / vid / "samples.npz").stat().st_size > 0


def check_same_flight(by_bus: dict[str, Any], by_logs: dict[str, Any]) -> None:
    """The bus carries states at 10 Hz, the logs every control tick: the same flight, though a
    path length measured on coarser samples is shorter (it misses the hover's jitter)."""
    assert abs(by_bus["time_to_goal_s"] - by_logs["time_to_goal_s"]) < 1.0
    assert np.isclose(by_bus["min_separation_m"], by_logs["min_separation_m"], atol=0.5)
    assert np.isclose(by_bus["max_tracking_error_m"], by_logs["max_tracking_error_m"], atol=0.5)
    assert by_bus["final_distance_to_target_m"] < 1.0
    assert 80.0 < by_bus["path_length_m"] <= 1.01 * by_logs["path_length_m"]
