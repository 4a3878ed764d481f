"""Unit tests of the companion's pure parts: URLs, MAVLink codec, frames, swarm codec."""

from __future__ import annotations

import numpy as np
import pymap3d
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.errors import MalformedMessage, UsageError
from companion.fly.frames import VehicleFrame, enu_to_ned, geodetic_to_mission
from companion.mavlink.codec import MavCodec
from companion.mavlink.flavour import Flavour, flavour_from_heartbeat
from companion.mavlink.types import GeoPoint
from companion.mavlink.url import parse_link_url
from companion.swarm import codec as sc
from companion.swarm.topics import Topics


def test_urls_parse_in_mavsdk_style() -> None:
    u = parse_link_url("udpin://0.0.0.0:14541")
    assert (u.scheme, u.host, u.port) == ("udpin", "0.0.0.0", 14541)
    assert parse_link_url("udpout://127.0.0.1:14550").scheme == "udpout"
    assert parse_link_url("tcpout://127.0.0.1:5760").port == 5760
    s = parse_link_url("serial:///dev/ttyACM0:57600")
    assert (s.device, s.baud) == ("/dev/ttyACM0", 57600)
    assert parse_link_url("serial:///dev/ttyUSB0").baud == 57600


@pytest.mark.parametrize("bad", ["udp://:14540", "14540", "udpin://host", "tcpout://h:99999"])
def test_bad_urls_name_the_url_and_the_forms(bad: str) -> None:
    with pytest.raises(UsageError, match="expected|port"):
        parse_link_url(bad)


def test_codec_roundtrip_and_garbage_is_counted() -> None:
    tx = MavCodec(7, 1)
    rx = MavCodec(255, 191)
    msg = tx.mav.local_position_ned_encode(1234, 1.0, -2.0, -3.0, 0.5, 0.25, -0.125)
    frame = tx.encode(msg)
    out = rx.decode(b"\x00\xffgarbage" + frame[:5]) + rx.decode(frame[5:])
    assert rx.counters.bad_frames >= 1
    got = [m for m in out if m.get_type() == "LOCAL_POSITION_NED"]
    # the truncated frame is lost; the stream resynchronises on the next complete one
    got += [m for m in rx.decode(frame) if m.get_type() == "LOCAL_POSITION_NED"]
    assert got, "a complete frame after garbage must decode"
    m = got[-1]
    assert (m.get_srcSystem(), m.time_boot_ms, m.x, m.vz) == (7, 1234, 1.0, -0.125)
    corrupt = bytearray(tx.encode(msg))
    corrupt[-1] ^= 0xFF  # bad CRC
    before = rx.counters.bad_frames
    assert [m for m in rx.decode(bytes(corrupt)) if m.get_type() == "LOCAL_POSITION_NED"] == []
    assert rx.counters.bad_frames > before


def test_flavours_decode_modes_like_the_autopilots() -> None:
    px4 = flavour_from_heartbeat(mavlink.MAV_AUTOPILOT_PX4)
    ardu = flavour_from_heartbeat(mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
    assert px4 == Flavour("px4") and ardu == Flavour("ardupilot")
    assert flavour_from_heartbeat(mavlink.MAV_AUTOPILOT_INVALID) is None
    assert px4.mode_name(6 << 16) == "OFFBOARD"
    assert px4.mode_name((4 << 16) | (3 << 24)) == "AUTO.LOITER"
    assert (px4.offboard.param2, px4.hold.param3, px4.land.param3) == (6, 3, 6)
    assert ardu.mode_name(4) == "GUIDED" and ardu.land.param2 == 9
    assert ardu.needs_mode_before_arm and not px4.needs_mode_before_arm


def test_vehicle_frame_matches_pymap3d_for_an_origin_far_away() -> None:
    mission = GeoPoint(47.397742, 8.545594, 488.0)
    vehicle = GeoPoint(47.3990, 8.5480, 492.0)  # ~230 m away, 4 m higher
    f = VehicleFrame.between(vehicle, mission)
    p_ned = np.array([12.0, -30.0, -20.0])
    lat, lon, alt = pymap3d.ned2geodetic(*p_ned, vehicle.lat_deg, vehicle.lon_deg, vehicle.alt_m)
    expect = geodetic_to_mission(GeoPoint(lat, lon, alt), mission)
    assert np.allclose(f.position_to_mission(p_ned), expect, atol=1e-6)
    # velocities: the rotation is within 1e-4 of the plain swap and round-trips exactly
    v = np.array([3.0, 4.0, -1.0])
    assert np.allclose(f.vector_to_mission(v), enu_to_ned(v), atol=1e-3)
    assert np.allclose(f.vector_to_ned(f.vector_to_mission(v)), v, atol=1e-12)
    assert np.allclose(f.position_to_ned(f.position_to_mission(p_ned)), p_ned, atol=1e-9)
    assert f.offset_m[2] == pytest.approx(4.0, abs=0.05)


def test_state_codec_roundtrip_and_rejections() -> None:
    m = sc.StateMsg("F1", 3, 1700000000.25, (1.0, 2.0, 3.0), (0.0, -1.0, 0.5), "go", True, True,
                    (0.0, 0.0, 1.0))  # fmt: skip
    assert sc.decode_state(sc.encode_state(m)) == m
    bad = [
        b"not json",
        b"[]",
        b'{"ver": 2, "kind": "state"}',
        sc.encode_state(m).replace(b'"q":[1.0,2.0,3.0]', b'"q":[1.0,2.0]'),
        sc.encode_state(m).replace(b'"t":1700000000.25', b'"t":"soon"'),
        sc.encode_state(m).replace(b'"esc":true', b'"esc":1'),
    ]
    for payload in bad:
        with pytest.raises(MalformedMessage):
            sc.decode_state(payload)
    with pytest.raises(MalformedMessage):
        sc.decode_state(b'{"ver":1,"kind":"state","t":NaN}')


def test_status_and_command_codec() -> None:
    s = sc.StatusMsg("L", False, "go", None, "lost", in_slot=True)
    assert sc.decode_status(sc.encode_status(s)) == s
    c = sc.CommandMsg("land", "operator", 12.5)
    assert sc.decode_command(sc.encode_command(c)) == c
    with pytest.raises(MalformedMessage, match="cmd"):
        sc.decode_command(b'{"ver":1,"kind":"cmd","cmd":"selfdestruct","from":"x"}')


def test_topics_are_under_the_mission_prefix() -> None:
    t = Topics("demo")
    assert t.state("F1") == "iapf/demo/F1/state"
    assert t.parse("iapf/demo/F1/status") == ("F1", "status")
    assert t.parse("iapf/demo/cmd") == ("", "cmd")
    assert t.parse("iapf/other/F1/state") is None
    assert t.parse("iapf/demo/F1/state/extra") is None


def test_run_progress_table_shows_phase_position_and_slot_error() -> None:
    import io
    from pathlib import Path

    from rich.console import Console

    from companion.fly.supervisor import Progress
    from companion.mission import load_mission

    mission = load_mission(Path(__file__).resolve().parents[2] / "missions" / "demo.yaml")
    prog = Progress(mission)
    t = Topics("demo")
    lead = sc.StateMsg("L", 1, 10.0, (40.0, 0.0, 15.0), (2.0, 0.0, 0.0), "go", True, False, None)
    fol = sc.StateMsg("F1", 1, 10.0, (33.07, -4.0, 15.0), (2.0, 0.0, 0.0), "go", True, False, None)
    prog.on_message(t, t.state("L"), sc.encode_state(lead))
    prog.on_message(t, t.state("F1"), sc.encode_state(fol))
    change = prog.on_message(
        t, t.status("F2"), sc.encode_status(sc.StatusMsg("F2", False, "go", None, "lost"))
    )
    assert change == ("F2", "offline (lost)")
    assert prog.on_message(t, t.state("L"), b"garbage") is None
    buf = io.StringIO()
    Console(file=buf, width=120).print(prog.table(3.0))
    text = buf.getvalue()
    assert "leader to target:   40.0 m" in text
    assert "offline (lost)" in text
    assert "33.1" in text and "0.00" in text  # F1 sits in its slot


def test_command_codec_carries_rtl_resume_and_a_target_vehicle() -> None:
    for cmd in ("rtl", "resume"):
        c = sc.CommandMsg(cmd, "operator", 3.0, vehicle="F1")  # type: ignore[arg-type]
        assert sc.decode_command(sc.encode_command(c)) == c
    every = sc.decode_command(b'{"ver":1,"kind":"cmd","cmd":"hold","from":"op"}')
    assert every.vehicle is None
    with pytest.raises(MalformedMessage, match="to"):
        sc.decode_command(b'{"ver":1,"kind":"cmd","cmd":"hold","from":"op","to":7}')


def test_flavours_name_the_rtl_mode_of_each_autopilot() -> None:
    assert Flavour("px4").rtl.name == "AUTO.RTL" and Flavour("px4").rtl.param3 == 5
    assert Flavour("ardupilot").rtl.name == "RTL" and Flavour("ardupilot").rtl.param2 == 6
