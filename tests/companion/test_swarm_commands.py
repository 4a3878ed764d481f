"""`iapf swarm` and the live view's keys against `iapf run` on the emulator (real sockets,
the run's own embedded broker, one companion process per vehicle)."""

from __future__ import annotations

import asyncio
import contextlib
import os
import pty
import re
import signal
import sys
from collections.abc import AsyncIterator
from pathlib import Path

import pytest

from companion.fly.merge import read_events
from tests.companion.test_flight import DEMO, ROOT, SPEEDUP, Watch, end_event, finish, start_run
from tests.support import wait_until

BROKER_LINE = re.compile(rb"swarm broker: (mqtt://[0-9.]+:\d+)")


async def broker_of(proc: asyncio.subprocess.Process, seen: bytearray) -> str:
    """The broker URL `iapf run` prints once its vehicles are up (reads its output)."""
    assert proc.stdout is not None
    async with asyncio.timeout(60.0):
        while (m := BROKER_LINE.search(seen)) is None:
            chunk = await proc.stdout.read(4096)
            assert chunk, "iapf run ended before naming its broker: " + seen.decode()
            seen += chunk
    return m[1].decode()


@contextlib.asynccontextmanager
async def stopped_on_failure(proc: asyncio.subprocess.Process) -> AsyncIterator[None]:
    """Whatever fails in the body, `iapf run` is stopped as Ctrl-C stops it (its vehicles,
    broker and companions with it), so no process outlives the test."""
    try:
        yield
    finally:
        if proc.returncode is None:
            proc.send_signal(signal.SIGINT)
            try:
                async with asyncio.timeout(60.0):
                    await proc.communicate()
            except TimeoutError:
                proc.kill()
                await proc.wait()


async def swarm(out: Path, *args: str) -> tuple[int, str]:
    """`iapf swarm ARGS`, signed with the operator key `iapf run` wrote in its run folder."""
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "companion", "swarm", *args, "--mission", "demo",
        "--keys", str(out / "keys"),
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT, cwd=ROOT,
    )  # fmt: skip
    out, _ = await proc.communicate()
    assert proc.returncode is not None
    return proc.returncode, out.decode()


def phases(out: Path, vid: str) -> list[str]:
    return [str(e["phase"]) for e in read_events(out / "vehicles" / vid) if e["event"] == "phase"]


@pytest.mark.timeout(240)  # three processes flying at --speedup 8 on a shared machine
async def test_iapf_swarm_land_lands_a_flying_swarm_and_vehicle_targets_one(
    tmp_path: Path,
) -> None:
    out = tmp_path / "run"
    proc = await start_run(out)
    seen = bytearray()
    async with stopped_on_failure(proc), asyncio.TaskGroup() as tg:
        url = await broker_of(proc, seen)
        watch = Watch(url)
        w = tg.create_task(watch.run())
        await wait_until(lambda: watch.phase("L") == "go", 60.0, "leader in go")
        rc, said = await swarm(out, "land", "--broker", url, "--vehicle", "F2")
        assert rc == 0 and "land sent to F2 of demo" in said, said
        await wait_until(lambda: watch.phase("F2") in ("land", "done"), 20.0, "F2 landing")
        assert watch.phase("L") == "go" and watch.phase("F1") == "go", "only F2 was told"
        rc, said = await swarm(out, "land", "--broker", url)
        assert rc == 0 and "every vehicle" in said
        rc, text = await finish(proc)
        w.cancel()
    assert rc == 1, seen.decode() + text  # the mission was not completed
    for vid in ("L", "F1", "F2"):
        assert "land" in phases(out, vid) and phases(out, vid)[-1] == "done", vid
        assert end_event(out, vid)["outcome"] == "swarm command land"
    targeted = [e for e in read_events(out / "vehicles" / "F2") if e["event"] == "command"]
    assert targeted[0]["command"] == "land"
    assert not [e for e in read_events(out / "vehicles" / "L") if e["event"] == "command"][1:]


@pytest.mark.timeout(240)  # three processes flying at --speedup 8 on a shared machine
async def test_iapf_swarm_hold_pauses_and_resume_finishes_the_mission(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = await start_run(out)
    seen = bytearray()
    ids = ("L", "F1", "F2")
    async with stopped_on_failure(proc), asyncio.TaskGroup() as tg:
        url = await broker_of(proc, seen)
        watch = Watch(url)
        w = tg.create_task(watch.run())
        await wait_until(lambda: watch.phase("L") == "go", 60.0, "leader in go")
        assert (await swarm(out, "hold", "--broker", url))[0] == 0
        await wait_until(lambda: all(watch.phase(v) == "paused" for v in ids), 20.0, "paused")
        # each stops under the law, then its autopilot holds (the logs are written as it goes)
        await wait_until(lambda: all(holding(out, v) for v in ids), 30.0, "autopilots holding")
        assert (await swarm(out, "resume", "--broker", url))[0] == 0
        rc, text = await finish(proc)
        w.cancel()
    assert rc == 0, seen.decode() + text  # resumed, then reached the target
    for vid in ids:
        p = phases(out, vid)
        assert p[p.index("paused") :][:3] == ["paused", "offboard", "go"], (vid, p)
        assert end_event(out, vid)["outcome"] == "success"
        stop = next(e for e in read_events(out / "vehicles" / vid) if e["event"] == "stopped")
        assert stop["stopped"] and stop["then"] == "hold", stop  # slow when handed over


def holding(out: Path, vid: str) -> bool:
    """``vid`` paused and its autopilot's hold is in (its events so far)."""
    events = read_events(out / "vehicles" / vid)
    k = next((i for i, e in enumerate(events) if e.get("phase") == "paused"), None)
    return k is not None and any(
        e["event"] == "action_done" and e.get("action") == "hold" for e in events[k:]
    )


@pytest.mark.timeout(240)  # three processes flying at --speedup 8 on a shared machine
async def test_a_key_in_the_live_view_lands_the_swarm(tmp_path: Path) -> None:
    out = tmp_path / "run"
    leader, terminal = pty.openpty()  # the live view and its keys need a terminal
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "companion", "run", str(DEMO), "--speedup", SPEEDUP,
        "--out", str(out), "--no-plots",
        stdin=terminal, stdout=terminal, stderr=terminal, cwd=ROOT,
        env={**os.environ, "COLUMNS": "150", "LINES": "40"},
    )  # fmt: skip
    os.close(terminal)
    screen = bytearray()
    loop = asyncio.get_running_loop()

    def on_output() -> None:
        try:
            screen.extend(os.read(leader, 65536))
        except OSError:  # the run ended and closed the terminal
            loop.remove_reader(leader)

    loop.add_reader(leader, on_output)
    async with stopped_on_failure(proc):
        await wait_keys_and_land(proc, leader, screen)
        os.close(leader)
    for vid in ("L", "F1", "F2"):
        assert end_event(out, vid)["outcome"] == "swarm command land", vid


async def wait_keys_and_land(
    proc: asyncio.subprocess.Process, leader: int, screen: bytearray
) -> None:
    loop = asyncio.get_running_loop()
    try:
        await wait_until(lambda: b"keys: h hold" in screen, 60.0, "the keys on screen")
        await wait_until(lambda: re.search(rb"L \(L\)\s*\S*\s*go", bytes(screen)) is not None,
                         60.0, "leader in go on screen")  # fmt: skip
        os.write(leader, b"l")
        await wait_until(lambda: b"land sent to every vehicle" in screen, 20.0, "land sent")
        async with asyncio.timeout(100.0):
            assert await proc.wait() == 1
    finally:
        loop.remove_reader(leader)
