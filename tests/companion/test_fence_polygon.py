"""The mission's box as an inclusion polygon on the autopilot (fence items over the MAVLink
mission protocol): the corners (pure), the upload to both emulated autopilots read back by a
plain pymavlink client, a breach of the box inside the cylinder, the items cleared at the end,
a lost MISSION_REQUEST_INT and MISSION_ACK retried, a fence held before kept."""

from __future__ import annotations

import asyncio
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import pymap3d
import pytest

from companion.errors import CommandRejected, WaitTimeout
from companion.mavlink.fence import (
    FenceUpload,
    box_corners_deg,
    polygon_items,
    same_polygon,
    upload_fence,
)
from companion.mavlink.link import MavlinkLink
from companion.mavlink.mission_protocol import FENCE, MissionChannel, MissionItem
from companion.mavlink.param_journal import ParamJournal
from companion.mavlink.url import parse_link_url
from companion.mission.schema import Geofence, Origin
from sim_bridge.fence_items import inside_polygon
from tests.companion.test_link import SOLO
from tests.sim_bridge.mavclient import emulator
from tests.support import free_udp_port_range, wait_until

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

ORIGIN = Origin(lat_deg=47.397742, lon_deg=8.545594, alt_m=488.0)  # SOLO's
BOX = Geofence(min_m=(-20.0, -20.0, 2.0), max_m=(60.0, 20.0, 30.0))  # SOLO's


def test_the_box_corners_go_to_wgs84_counter_clockwise_from_the_mission_origin() -> None:
    corners = box_corners_deg(BOX, ORIGIN)
    assert len(corners) == 4
    back = [pymap3d.geodetic2enu(lat, lon, ORIGIN.alt_m, ORIGIN.lat_deg, ORIGIN.lon_deg,
                                 ORIGIN.alt_m)[:2] for lat, lon in corners]  # fmt: skip
    want = [(-20.0, -20.0), (60.0, -20.0), (60.0, 20.0), (-20.0, 20.0)]
    for (e, n), (we, wn) in zip(back, want, strict=True):
        assert math.isclose(e, we, abs_tol=0.01) and math.isclose(n, wn, abs_tol=0.01)
    # 20 m north of the origin is 20 m / (about 111.2 km per degree) of latitude further
    assert math.isclose(corners[2][0] - ORIGIN.lat_deg, 20.0 / 111_200.0, rel_tol=0.01)
    assert corners[1][1] > ORIGIN.lon_deg > corners[0][1]  # east is +x
    items = polygon_items(corners)
    assert [it.command for it in items] == [5001] * 4  # FENCE_POLYGON_VERTEX_INCLUSION
    assert all(it.params[0] == 4.0 and it.frame == 0 for it in items)  # 4 vertices, GLOBAL
    assert [(it.x_deg, it.y_deg) for it in items] == corners


def test_point_in_polygon_of_the_emulator() -> None:
    square = np.array([(0.0, 0.0), (10.0, 0.0), (10.0, 10.0), (0.0, 10.0)])
    assert inside_polygon(square, 5.0, 5.0)
    assert not inside_polygon(square, 11.0, 5.0) and not inside_polygon(square, 5.0, -0.1)
    notch = np.array([(0.0, 0.0), (10.0, 0.0), (10.0, 10.0), (5.0, 5.0), (0.0, 10.0)])
    assert inside_polygon(notch, 2.0, 1.0) and not inside_polygon(notch, 5.0, 8.0)


def _download(port: int) -> list[Any]:
    """A plain pymavlink client on the emulator's GCS port: every fence item, by the book."""
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255,
                                      source_component=190, dialect="ardupilotmega")  # fmt: skip
    try:
        assert conn.wait_heartbeat(timeout=10) is not None
        conn.mav.mission_request_list_send(1, 1, FENCE)
        count = conn.recv_match(type="MISSION_COUNT", blocking=True, timeout=5)
        assert count is not None and count.mission_type == FENCE
        items = []
        for seq in range(count.count):
            conn.mav.mission_request_int_send(1, 1, seq, FENCE)
            it = conn.recv_match(type="MISSION_ITEM_INT", blocking=True, timeout=5)
            assert it is not None and it.seq == seq
            items.append(it)
        if items:
            conn.mav.mission_ack_send(1, 1, 0, FENCE)
        return items
    finally:
        conn.close()


def _solo(tmp_path: Path) -> Path:
    mission = tmp_path / "solo.yaml"
    mission.write_text(SOLO)
    return mission


async def _upload(port: int, journal: ParamJournal) -> FenceUpload:
    async with MavlinkLink(parse_link_url(f"udpin://127.0.0.1:{port}"), name="t") as link:
        await link.wait_connected(20.0)
        return await upload_fence(link, BOX, (0.0, 0.0, 0.0), 3.0, journal, origin=ORIGIN)


async def _fly_north_out_of_the_box(port: int, journal: ParamJournal) -> float:
    """Take off, stream north until the fence's RTL; how far north it was then [m]."""
    async with MavlinkLink(parse_link_url(f"udpin://127.0.0.1:{port}"), name="t") as link:
        await link.wait_connected(20.0)
        await wait_until(lambda: bool((s := link.status()) and s.prearm_ok and s.home_set),
                         20.0, "ready to arm")  # fmt: skip
        if link.flavour.name == "px4":
            await journal.remember(link, "MIS_TAKEOFF_ALT")
        await link.takeoff(5.0)
        await wait_until(lambda: (g := link.global_fix()) is not None and g.relative_alt_m > 4.5,
                         30.0, "takeoff to 5 m")  # fmt: skip
        here = link.kinematics()
        assert here is not None

        async def stream_north() -> None:
            while True:
                link.send_setpoint((6.0, 0.0, 0.0), (0.0, 0.0, 0.0))
                await asyncio.sleep(0.05)

        async with asyncio.TaskGroup() as tg:
            task = tg.create_task(stream_north())
            if link.flavour.name == "px4":
                await asyncio.sleep(0.5)  # PX4 takes OFFBOARD once setpoints stream
            await link.enter_offboard()
            try:
                await wait_until(lambda: (s := link.status()) is not None
                                 and s.mode == link.flavour.rtl.name, 60.0, "the fence's RTL")  # fmt: skip
            finally:
                task.cancel()
        kin = link.kinematics()
        assert kin is not None
        texts = [t for _, t in link.take_statustexts()]
        assert any("polygon" in t.lower() for t in texts), texts
        restored = await journal.restore(link)
        assert restored and all(r.ok for r in restored), restored
        return kin.pos_ned_m[0] - here.pos_ned_m[0]


@pytest.mark.timeout(180)
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_the_box_polygon_is_uploaded_enforced_inside_the_cylinder_and_cleared(
    autopilot: str, tmp_path: Path
) -> None:
    gcs = free_udp_port_range(1)
    args = ("--mission", str(_solo(tmp_path)), "--autopilot", autopilot, "--gcs-port", str(gcs),
            "--boot-s", "1", "--speedup", "2", "--log-level", "error")  # fmt: skip
    with emulator(*args) as emu:
        journal = ParamJournal("t")
        up = asyncio.run(_upload(emu.base_port, journal))
        assert up.no_polygon == "" and up.polygon_deg == box_corners_deg(BOX, ORIGIN)
        assert up.verified  # read back vertex by vertex
        # the cylinder stays, around the start, holding the whole box (corner (60, 20) + 3 m)
        radius = up.params.get("GF_MAX_HOR_DIST") or up.params["FENCE_RADIUS"]
        assert radius == math.ceil(math.hypot(60.0, 20.0) + 3.0) == 67.0
        if autopilot == "ardupilot":
            assert up.params["FENCE_TYPE"] == 7.0  # altitude + circle + polygon
        items = _download(gcs)
        assert [(it.x, it.y) for it in items] == [
            (round(lat * 1e7), round(lon * 1e7)) for lat, lon in box_corners_deg(BOX, ORIGIN)
        ]
        assert all(it.command == 5001 and it.param1 == 4 for it in items)
        north = asyncio.run(_fly_north_out_of_the_box(emu.base_port, journal))
        # the box's north side is 20 m north of the start; the cylinder would be 67 m
        assert 19.0 < north < 30.0, f"breached at the polygon's side, not at {north:.1f} m"
        assert _download(gcs) == [], "the journal cleared the fence items it uploaded"


async def _upload_with_retries(port: int) -> tuple[FenceUpload, ParamJournal]:
    journal = ParamJournal("t")
    async with MavlinkLink(parse_link_url(f"udpin://127.0.0.1:{port}"), name="t",
                           command_timeout_s=0.5) as link:  # fmt: skip
        await link.wait_connected(20.0)
        up = await upload_fence(link, BOX, (0.0, 0.0, 0.0), 3.0, journal, origin=ORIGIN)
    return up, journal


@pytest.mark.timeout(120)
def test_a_lost_mission_request_and_ack_are_retried(tmp_path: Path) -> None:
    gcs = free_udp_port_range(1)
    with emulator("--mission", str(_solo(tmp_path)), "--gcs-port", str(gcs), "--boot-s", "1",
                  "--drop-first", "MISSION_REQUEST_INT,MISSION_ACK") as emu:  # fmt: skip
        up, _ = asyncio.run(_upload_with_retries(emu.base_port))
        assert up.no_polygon == "" and len(up.polygon_deg) == 4
        assert len(_download(gcs)) == 4
    # the first request for item 0 and the upload's ACK were withheld: the count and the
    # last item were sent again
    assert "withheld 0 COMMAND_ACKs and 2 first replies" in emu.stderr, emu.stderr[-1500:]


async def _up_and_down(port: int) -> list[MissionItem]:
    async with MavlinkLink(parse_link_url(f"udpin://127.0.0.1:{port}"), name="t",
                           command_timeout_s=0.5) as link:  # fmt: skip
        await link.wait_connected(20.0)
        channel = link.mission_protocol()
        await channel.upload(FENCE, polygon_items(box_corners_deg(BOX, ORIGIN)))
        return await channel.download(FENCE)


@pytest.mark.timeout(120)
def test_the_fence_items_are_read_back_through_lost_replies(tmp_path: Path) -> None:
    with emulator("--mission", str(_solo(tmp_path)), "--boot-s", "1",
                  "--drop-first", "MISSION_COUNT,MISSION_ITEM_INT") as emu:  # fmt: skip
        back = asyncio.run(_up_and_down(emu.base_port))
    corners = box_corners_deg(BOX, ORIGIN)
    assert same_polygon(back, corners)
    assert [it.frame for it in back] == [mavlink.MAV_FRAME_GLOBAL] * 4
    # the download's count and its first item were withheld: the list and item 0 asked again
    assert "withheld 0 COMMAND_ACKs and 2 first replies" in emu.stderr, emu.stderr[-1500:]


async def _upload_onto(port: int, held: list[MissionItem]) -> tuple[FenceUpload, Any]:
    """An autopilot that holds ``held`` as its fence before the companion comes."""
    journal = ParamJournal("t")
    async with MavlinkLink(parse_link_url(f"udpin://127.0.0.1:{port}"), name="t") as link:
        await link.wait_connected(20.0)
        channel = link.mission_protocol()
        await channel.upload(FENCE, held)
        up = await upload_fence(link, BOX, (0.0, 0.0, 0.0), 3.0, journal, origin=ORIGIN)
        await journal.restore(link)
        return up, await channel.count(FENCE)


@pytest.mark.timeout(120)
def test_a_fence_the_autopilot_held_before_is_kept_and_the_cylinder_flown(
    tmp_path: Path,
) -> None:
    with emulator("--mission", str(_solo(tmp_path)), "--autopilot", "ardupilot",
                  "--boot-s", "1") as emu:  # fmt: skip
        theirs = polygon_items(box_corners_deg(Geofence(min_m=(-5.0, -5.0, 0.0),
                                                        max_m=(5.0, 5.0, 10.0)), ORIGIN))  # fmt: skip
        up, held_after = asyncio.run(_upload_onto(emu.base_port, theirs))
    assert up.polygon_deg == [] and "already holds 4 fence items" in up.no_polygon
    assert up.params["FENCE_TYPE"] == 3.0  # no polygon bit
    assert held_after == 4, "their fence is still there after the journal's restore"


async def _refusals(port: int) -> None:
    async with MavlinkLink(parse_link_url(f"udpin://127.0.0.1:{port}"), name="t") as link:
        await link.wait_connected(20.0)
        channel = link.mission_protocol()
        corners = box_corners_deg(BOX, ORIGIN)
        exclusion = [MissionItem(5002, 0, (4.0, 0.0, 0.0, 0.0), lat, lon) for lat, lon in corners]
        with pytest.raises(CommandRejected, match=r"fence items\) refused by .*"
                                                  r"MAV_MISSION_UNSUPPORTED \(3\)"):  # fmt: skip
            await channel.upload(FENCE, exclusion)
        too_many = polygon_items(corners * 17)  # 68 vertices: more than the autopilot holds
        with pytest.raises(CommandRejected, match="MAV_MISSION_NO_SPACE"):
            await channel.upload(FENCE, too_many)
        assert await channel.count(FENCE) == 0, "nothing refused was kept"


@pytest.mark.timeout(60)
def test_fence_items_the_autopilot_cannot_take_are_refused_with_its_result(
    tmp_path: Path,
) -> None:
    with emulator("--mission", str(_solo(tmp_path)), "--boot-s", "1") as emu:
        asyncio.run(_refusals(emu.base_port))


async def test_silence_is_a_timeout_naming_the_reply_and_the_peer() -> None:
    """Unit: a channel whose messages all go nowhere (no autopilot behind it)."""
    sent: list[Any] = []
    codec = ardupilotmega.MAVLink(None, srcSystem=1, srcComponent=191)
    channel = MissionChannel(codec, sent.append, (1, 1), "udpin://127.0.0.1:1",
                             timeout_s=0.01, retries=2)  # fmt: skip
    with pytest.raises(WaitTimeout, match=r"MISSION_REQUEST_INT for the fence items from "
                                          r"udpin://127.0.0.1:1 \(3 attempts"):  # fmt: skip
        await channel.upload(FENCE, polygon_items(box_corners_deg(BOX, ORIGIN)))
    assert [m.get_type() for m in sent] == ["MISSION_COUNT"] * 3  # the count, sent again
