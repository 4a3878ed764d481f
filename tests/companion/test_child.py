"""`iapf run`'s children: beside a free-running emulator the companions run at a lower
priority (the emulator stands for autopilots with processors of their own)."""

from __future__ import annotations

import asyncio
import os
import sys
from pathlib import Path

from companion.fly.supervisor import COMPANION_NICE, Child


async def niceness_of_child(tmp_path: Path, nice: int) -> int:
    child = Child(
        "probe",
        [sys.executable, "-c", "import os; print(os.nice(0), flush=True)"],
        tmp_path / f"probe{nice}.log",
        nice=nice,
    )
    async with asyncio.TaskGroup() as pumps:
        await child.start(pumps, wait_ready_s=None)
        assert await child.wait() == 0
        await child.stop(5.0)
    return int((tmp_path / f"probe{nice}.log").read_text().split()[0])


async def test_a_child_runs_at_the_niceness_it_is_given_on_top_of_ours(tmp_path: Path) -> None:
    ours = os.nice(0)
    assert await niceness_of_child(tmp_path, 0) == ours
    assert await niceness_of_child(tmp_path, COMPANION_NICE) == min(ours + COMPANION_NICE, 19)
