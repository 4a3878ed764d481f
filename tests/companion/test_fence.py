"""The mission's geofence on the autopilot, and every changed parameter restored at the end:
the parameters (pure), a breach on both emulated autopilots over real UDP, and a companion
run whose parameters read back as they were before it."""

from __future__ import annotations

import asyncio
import math
import sys
from collections.abc import AsyncIterator
from pathlib import Path

import pytest

from companion.fly.merge import read_events
from companion.mavlink.fence import fence_params, upload_fence
from companion.mavlink.link import MavlinkLink
from companion.mavlink.mission_protocol import FENCE
from companion.mavlink.param_journal import ParamJournal
from companion.mavlink.url import parse_link_url
from companion.mission.schema import Geofence, Origin
from tests.companion.conftest import Mosquitto
from tests.companion.test_link import SOLO
from tests.support import free_udp_port_range, one_emulator, wait_until

BOX = Geofence(min_m=(-40.0, -40.0, 2.0), max_m=(40.0, 40.0, 20.0))
ORIGIN = Origin(lat_deg=47.397742, lon_deg=8.545594, alt_m=488.0)
FENCE_PARAMS = {
    "px4": ("GF_ACTION", "GF_MAX_HOR_DIST", "GF_MAX_VER_DIST"),
    "ardupilot": ("FENCE_ENABLE", "FENCE_TYPE", "FENCE_ACTION", "FENCE_ALT_MAX", "FENCE_RADIUS"),
}


def test_each_vehicle_gets_the_cylinder_around_its_start_that_holds_the_box() -> None:
    # farthest corners (-40, +-40) from home (10, 0): hypot(50, 40) = 64.03, + 3 m of home
    # slack, rounded up to whole metres
    ardu = fence_params("ardupilot", BOX, (10.0, 0.0, 0.0), 3.0)
    assert ardu == {"FENCE_TYPE": 3.0, "FENCE_RADIUS": 68.0, "FENCE_ALT_MAX": 23.0,
                    "FENCE_ACTION": 1.0, "FENCE_ENABLE": 1.0}  # fmt: skip
    assert list(ardu)[-1] == "FENCE_ENABLE", "enabled once the rest is in"
    with_polygon = fence_params("ardupilot", BOX, (10.0, 0.0, 0.0), 3.0, polygon=True)
    assert with_polygon == {**ardu, "FENCE_TYPE": 7.0}  # + the polygon bit 4, same cylinder
    assert fence_params("px4", BOX, (10.0, 0.0, 0.0), 3.0, polygon=True) == fence_params(
        "px4", BOX, (10.0, 0.0, 0.0), 3.0
    )  # PX4: the polygon's action is GF_ACTION
    px4 = fence_params("px4", BOX, (10.0, 0.0, 0.0), 3.0)
    assert px4 == {"GF_MAX_HOR_DIST": 68.0, "GF_MAX_VER_DIST": 23.0, "GF_ACTION": 3.0}
    land = BOX.model_copy(update={"breach_action": "land"})
    assert fence_params("px4", land, (0.0, 0.0, 0.0), 0.0)["GF_ACTION"] == 5.0
    assert fence_params("ardupilot", land, (0.0, 0.0, 0.0), 0.0)["FENCE_ACTION"] == 2.0
    # every point of the box is inside the cylinder, whatever the vehicle's start in it
    for hx, hy in ((-40.0, -40.0), (0.0, 0.0), (39.0, -12.0)):
        r = fence_params("px4", BOX, (hx, hy, 0.0), 0.0)["GF_MAX_HOR_DIST"]
        assert all(math.hypot(x - hx, y - hy) <= r for x in (-40, 40) for y in (-40, 40))


@pytest.fixture(params=["px4", "ardupilot"])
async def emulator(request: pytest.FixtureRequest) -> AsyncIterator[tuple[str, int]]:
    async with one_emulator(
        "--autopilot", request.param, "--fidelity", "ideal", "--boot-s",
        "1", "--speedup", "2", "--log-level", "error",
    ) as base:  # fmt: skip
        yield request.param, base


@pytest.mark.timeout(120)
async def test_a_setpoint_stream_out_of_the_fence_triggers_the_breach_action(
    emulator: tuple[str, int],
) -> None:
    autopilot, port = emulator
    async with MavlinkLink(parse_link_url(f"udpin://127.0.0.1:{port}"), name="t") as link:
        await link.wait_connected(20.0)
        journal = ParamJournal("t")
        before = {n: await link.get_param(n) for n in FENCE_PARAMS[autopilot]}
        written = (await upload_fence(link, BOX, (0.0, 0.0, 0.0), 3.0, journal)).params
        radius = written.get("GF_MAX_HOR_DIST") or written["FENCE_RADIUS"]
        assert radius == 60.0  # hypot(40, 40) + 3, rounded up
        await wait_until(lambda: bool((s := link.status()) and s.prearm_ok and s.home_set),
                         20.0, "ready to arm")  # fmt: skip
        if autopilot == "px4":
            await journal.remember(link, "MIS_TAKEOFF_ALT")
        await link.takeoff(5.0)
        await wait_until(lambda: (g := link.global_fix()) is not None and g.relative_alt_m > 4.5,
                         30.0, "takeoff to 5 m")  # fmt: skip
        here = link.kinematics()  # above home (local positions are at the EKF origin)
        assert here is not None
        rtl = link.flavour.rtl.name

        async def stream_north() -> None:
            while True:
                link.send_setpoint((8.0, 0.0, 0.0), (0.0, 0.0, 0.0))
                await asyncio.sleep(0.05)

        async with asyncio.TaskGroup() as tg:
            task = tg.create_task(stream_north())
            if autopilot == "px4":
                await asyncio.sleep(0.5)  # PX4 takes OFFBOARD once setpoints stream
            await link.enter_offboard()
            try:
                await wait_until(lambda: (s := link.status()) is not None and s.mode == rtl,
                                 60.0, "the fence's RTL")  # fmt: skip
            finally:
                task.cancel()
        kin = link.kinematics()
        assert kin is not None
        north = kin.pos_ned_m[0] - here.pos_ned_m[0]
        assert 58.0 < north < 70.0, f"breached at the 60 m circle, not at {north:.1f} m"
        texts = [t for _, t in link.take_statustexts()]
        assert any("Geofence violated" in t or "Fence Breached" in t for t in texts), texts
        # everything the journal changed is back, read back from the autopilot
        restored = await journal.restore(link)
        assert restored and all(r.ok for r in restored), restored
        after = {n: await link.get_param(n) for n in FENCE_PARAMS[autopilot]}
        assert after == before
        if autopilot == "px4":
            assert await link.get_param("MIS_TAKEOFF_ALT") == 2.5  # PX4's default, not 5


@pytest.fixture(params=["px4", "ardupilot"])
async def solo_emulator(
    request: pytest.FixtureRequest, tmp_path: Path
) -> AsyncIterator[tuple[str, Path, int, int]]:
    mission = tmp_path / "solo.yaml"
    mission.write_text(SOLO)
    base, gcs = free_udp_port_range(1), free_udp_port_range(1)
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "sim_bridge", "--mission", str(mission), "--base-port", str(base),
        "--gcs-port", str(gcs), "--autopilot", request.param, "--speedup", "5", "--lockstep",
        "--log-level", "error",
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.DEVNULL,
    )  # fmt: skip
    assert proc.stdout is not None
    async with asyncio.timeout(30):
        while (await proc.stdout.readline()).strip() != b"READY":
            pass
    try:
        yield request.param, mission, base, gcs
    finally:
        proc.terminate()
        await proc.wait()


# what a companion with --raise-limits changes on each (SOLO's limits are the defaults: a_max
# 4 m/s^2, descent 2 m/s and, on ArduCopter, climb 3 m/s lie above the autopilots' defaults)
CHANGED = {
    "px4": ("MIS_TAKEOFF_ALT", "MPC_ACC_HOR", "MPC_Z_VEL_MAX_DN", *FENCE_PARAMS["px4"]),
    "ardupilot": ("WPNAV_ACCEL", "WPNAV_SPEED_UP", "WPNAV_SPEED_DN", *FENCE_PARAMS["ardupilot"]),
}


@pytest.mark.timeout(240)
async def test_after_a_companion_run_every_parameter_it_changed_reads_as_before(
    solo_emulator: tuple[str, Path, int, int], tmp_path: Path, mosquitto: Mosquitto
) -> None:
    autopilot, mission, base, gcs = solo_emulator
    names = CHANGED[autopilot]
    logs = tmp_path / "L"
    async with MavlinkLink(parse_link_url(f"udpin://127.0.0.1:{gcs}"), name="gcs",
                           component_id=190) as ground:  # fmt: skip
        await ground.wait_connected(60.0)
        before = {n: await ground.get_param(n) for n in names}
        comp = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "companion", "companion", "--lockstep", "--mission",
            str(mission), "--vehicle", "L", "--connect", f"udpin://127.0.0.1:{base}",
            "--broker", mosquitto.url, "--log", str(logs), "--insecure", "--raise-limits",
            stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.PIPE,
        )  # fmt: skip
        async with asyncio.timeout(200):
            _, err = await comp.communicate()
        assert comp.returncode == 0, err.decode()[-2000:]
        after = {n: await ground.get_param(n) for n in names}
        assert await ground.mission_protocol().count(FENCE) == 0, "its fence items cleared"
    events = list(read_events(logs))
    fence = next(e for e in events if e["event"] == "fence")
    assert fence["action"] == "rtl" and set(fence["params"]) == set(FENCE_PARAMS[autopilot])
    assert len(fence["polygon"]) == 4 and fence["no_polygon"] == ""  # the box went up too
    assert any(e["event"] == "undone" and e["what"] == "fence items" for e in events)
    changed = {n for n in names if n in fence["params"] and fence["params"][n] != before[n]}
    assert changed, "the fence changed parameters during the flight"
    restored = next(e for e in events if e["event"] == "params_restored")
    assert set(restored["params"]) == set(names) and restored["failed"] == []
    assert after == before


@pytest.mark.timeout(240)
@pytest.mark.parametrize("solo_emulator", ["px4"], indirect=True)
async def test_a_companion_stopped_by_sigterm_in_the_air_restores_its_parameters(
    solo_emulator: tuple[str, Path, int, int], tmp_path: Path, mosquitto: Mosquitto
) -> None:
    autopilot, mission, base, gcs = solo_emulator
    names = CHANGED[autopilot]
    logs = tmp_path / "L"
    async with MavlinkLink(parse_link_url(f"udpin://127.0.0.1:{gcs}"), name="gcs",
                           component_id=190) as ground:  # fmt: skip
        await ground.wait_connected(60.0)
        before = {n: await ground.get_param(n) for n in names}
        comp = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "companion", "companion", "--lockstep", "--mission",
            str(mission), "--vehicle", "L", "--connect", f"udpin://127.0.0.1:{base}",
            "--broker", mosquitto.url, "--log", str(logs), "--insecure", "--raise-limits",
            stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.DEVNULL,
        )  # fmt: skip
        try:
            await wait_until(
                lambda: any(e["event"] == "action_done" and e["action"] == "arm_takeoff"
                            for e in read_events(logs)),
                120.0, "armed and taking off",
            )  # fmt: skip
            during = await ground.get_param("MIS_TAKEOFF_ALT")
            assert during != before["MIS_TAKEOFF_ALT"], "the takeoff changed it"
            comp.terminate()
            async with asyncio.timeout(60):
                rc = await comp.wait()
        finally:
            if comp.returncode is None:
                comp.kill()
                await comp.wait()
        assert rc == 130
        after = {n: await ground.get_param(n) for n in names}
    assert after == before
    restored = [e for e in read_events(logs) if e["event"] == "params_restored"]
    assert restored and restored[-1]["failed"] == []


@pytest.mark.timeout(120)
@pytest.mark.parametrize("emulator", ["px4"], indirect=True)
async def test_the_mavsdk_backend_uploads_and_restores_the_fence_too(
    emulator: tuple[str, int],
) -> None:
    """GF_ACTION is an INT32: MAVSDK's float calls refuse it (WRONG_TYPE), the int ones work."""
    from companion.mavlink.mavsdk_link import MavsdkLink

    _, port = emulator
    async with MavsdkLink(parse_link_url(f"udpin://127.0.0.1:{port}"), name="t") as link:
        await link.wait_connected(30.0)
        before = {n: await link.get_param(n) for n in FENCE_PARAMS["px4"]}
        journal = ParamJournal("t")
        up = await upload_fence(link, BOX, (0.0, 0.0, 0.0), 3.0, journal, origin=ORIGIN)
        written = up.params
        assert {n: await link.get_param(n) for n in written} == written
        # the polygon through MAVSDK's geofence plugin, read back through it
        assert len(up.polygon_deg) == 4 and up.no_polygon == ""
        fence_items = link.mission_protocol()
        assert await fence_items.count(FENCE) == 4
        assert all(r.ok for r in await journal.restore(link))
        assert {n: await link.get_param(n) for n in FENCE_PARAMS["px4"]} == before
        assert await fence_items.count(FENCE) == 0, "the journal cleared it"
