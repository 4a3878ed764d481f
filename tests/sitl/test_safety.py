"""Ctrl-C on a companion flying real firmware leaves its vehicle holding altitude (ArduCopter
BRAKE, PX4 AUTO.LOITER), checked afterwards on the autopilot's own telemetry."""

from __future__ import annotations

import asyncio
import contextlib
import signal
import sys
from collections.abc import AsyncIterator
from pathlib import Path

import pytest

from companion.fly import sitl
from companion.fly.merge import read_events
from companion.fly.supervisor import free_tcp_port
from companion.mavlink.link import MavlinkLink
from companion.mavlink.url import parse_link_url
from companion.mission import load_mission
from tests.companion.conftest import Mosquitto
from tests.sitl.conftest import ROOT, processes_under
from tests.support import TIMEOUT_SCALE, wait_until

pytestmark = pytest.mark.sitl

SOLO = """\
schema_version: 1
name: sitl_solo
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
vehicles:
  - {id: L, start_m: [0.0, 0.0, 10.0]}
leader: L
target_m: [200.0, 0.0, 10.0]
limits: {v_max_m_s: 3.0, a_max_m_s2: 2.0}
"""

HOLD_MODE = {"arducopter": "BRAKE", "px4": "AUTO.LOITER"}


def phases(folder: Path) -> list[str]:
    return [str(e["phase"]) for e in read_events(folder) if e["event"] == "phase"]


@contextlib.asynccontextmanager
async def solo_companion(
    fw: sitl.Firmware, tmp_path: Path, base: int, flown: str = SOLO
) -> AsyncIterator[tuple[str, Path, asyncio.subprocess.Process]]:
    """One SITL instance booted where SOLO puts its vehicle, a mosquitto, and a companion
    flying the mission text ``flown``: yields (connect URL, its log folder, its process)."""
    booted = tmp_path / "solo.yaml"
    booted.write_text(SOLO)
    path = tmp_path / "flown.yaml"
    path.write_text(flown)
    specs = sitl.plan_instances(
        fw, load_mission(booted), tmp_path / "sitl", instance_base=base,
        start_time_s=sitl.next_start_second(),
    )  # fmt: skip
    port = free_tcp_port()
    conf = tmp_path / "mosquitto.conf"
    conf.write_text(f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\n")
    broker = Mosquitto(port, conf)
    broker.start()
    try:
        async with sitl.SitlFleet(specs) as fleet:
            await fleet.wait_ready(until="position", timeout_s=100.0)
            url = fleet.connect_urls["L"]
            logs = tmp_path / "L"
            comp = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "companion", "companion", "--mission", str(path),
                "--vehicle", "L", "--connect", url, "--broker", broker.url, "--log", str(logs),
                "--insecure",
                stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.DEVNULL, cwd=ROOT,
            )  # fmt: skip
            try:
                yield url, logs, comp
            finally:
                if comp.returncode is None:
                    comp.kill()
                    await comp.wait()
    finally:
        broker.stop()
    assert processes_under(tmp_path / "sitl") == []


async def interrupt_and_watch(fw: sitl.Firmware, tmp_path: Path, base: int) -> None:
    async with solo_companion(fw, tmp_path, base) as (url, logs, comp):
        await wait_until(lambda: "go" in phases(logs), 120.0, "flying the mission")
        comp.send_signal(signal.SIGINT)
        async with asyncio.timeout(30 * TIMEOUT_SCALE):
            assert await comp.wait() == 130
        stop = [e for e in read_events(logs) if e["event"] == "safe_stop"]
        assert stop and stop[0]["action"] == "hold"
        async with MavlinkLink(parse_link_url(url), name="watch") as watch:
            await watch.wait_connected(30.0 * TIMEOUT_SCALE)
            first = await watch.next_kinematics(5.0 * TIMEOUT_SCALE)
            alt0 = -first.pos_ned_m[2]
            assert alt0 > 7.0, f"at {alt0:.1f} m when stopped"
            lowest = alt0
            while True:
                k = await watch.next_kinematics(5.0 * TIMEOUT_SCALE)
                lowest = min(lowest, -k.pos_ned_m[2])
                if k.time_boot_s - first.time_boot_s >= 10.0:
                    break
            st = watch.status()
            assert st is not None and st.armed
            assert st.mode == HOLD_MODE[fw.kind], st.mode
        assert alt0 - lowest < 1.0, f"sank from {alt0:.2f} m to {lowest:.2f} m in 10 s"


@pytest.mark.timeout(240)
async def test_ctrl_c_leaves_an_arducopter_holding_altitude(
    arducopter: sitl.Firmware, tmp_path: Path
) -> None:
    await interrupt_and_watch(arducopter, tmp_path, base=6)


@pytest.mark.timeout(240)
async def test_ctrl_c_leaves_a_px4_holding_altitude(px4: sitl.Firmware, tmp_path: Path) -> None:
    await interrupt_and_watch(px4, tmp_path, base=6)


async def refuse_far_start(fw: sitl.Firmware, tmp_path: Path, base: int) -> None:
    """The firmware boots where the mission puts the vehicle; the companion is given the same
    mission with its origin 1 km further south: it refuses, and the autopilot stays disarmed."""
    far = SOLO.replace("lat_deg: 47.397742", "lat_deg: 47.388749")
    async with solo_companion(fw, tmp_path, base, far) as (url, logs, comp):
        async with asyncio.timeout(120):
            assert await comp.wait() == 1
        ends = [e for e in read_events(logs) if e["event"] == "end"]
        outcome = str(ends[-1]["outcome"]) if ends else ""
        assert outcome.startswith("refused to start: "), outcome
        assert 990.0 < float(outcome.split()[3]) < 1010.0, outcome
        async with MavlinkLink(parse_link_url(url), name="watch") as watch:
            await watch.wait_connected(30.0 * TIMEOUT_SCALE)
            await watch.next_kinematics(5.0 * TIMEOUT_SCALE)
            st = watch.status()
            assert st is not None and not st.armed


@pytest.mark.timeout(200)
async def test_a_px4_booted_1_km_from_its_start_is_not_armed(
    px4: sitl.Firmware, tmp_path: Path
) -> None:
    await refuse_far_start(px4, tmp_path, base=8)
