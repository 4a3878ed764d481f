"""The link believes only its autopilot: spoofed own-sysid telemetry from another address or
component, NaN fields and far-future time_boot_ms are dropped and counted, a clock that jumps
back is a reboot (the link re-syncs, the control loop is not stalled). Real UDP sockets and real
pymavlink encoding; a hypothesis test throws random and hostile packets at the input path."""

from __future__ import annotations

import asyncio
import math
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.mavlink.gate import TelemetryGate
from companion.mavlink.link import MavlinkLink
from companion.mavlink.url import parse_link_url
from tests.support import free_udp_port_range, wait_until

AUTOPILOT = ("127.0.0.1", 47001)  # a datagram source address for the in-process tests


class Sender:
    """Encodes MAVLink 2 as one system/component would (pymavlink) and sends it over UDP."""

    def __init__(self, sysid: int = 1, compid: int = 1) -> None:
        self.mav = mavlink.MAVLink(None, sysid, compid)
        self.transport: asyncio.DatagramTransport | None = None

    def pack(self, msg: Any) -> bytes:
        data: bytes = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return data

    def heartbeat(self) -> bytes:
        return self.pack(
            self.mav.heartbeat_encode(
                mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 4
            )
        )

    def position(self, t_s: float, x: float = 0.0, vx: float = 0.0) -> bytes:
        ms = int(t_s * 1000) & 0xFFFFFFFF
        return self.pack(self.mav.local_position_ned_encode(ms, x, 0.0, -10.0, vx, 0.0, 0.0))

    async def open(self, port: int) -> Sender:
        loop = asyncio.get_running_loop()
        self.transport, _ = await loop.create_datagram_endpoint(
            asyncio.DatagramProtocol, local_addr=("127.0.0.1", 0), remote_addr=("127.0.0.1", port)
        )
        return self

    def send(self, data: bytes) -> None:
        assert self.transport is not None
        self.transport.sendto(data)

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()


async def test_spoofs_nan_and_far_future_are_dropped_and_a_reboot_resyncs() -> None:
    port = free_udp_port_range(1)
    async with MavlinkLink(parse_link_url(f"udpin://127.0.0.1:{port}"), name="t") as link:
        ap = await Sender(1, 1).open(port)
        stranger = await Sender(1, 1).open(port)  # own sysid and component, another address
        try:
            ap.send(ap.heartbeat())
            for k in range(5):
                ap.send(ap.position(10.0 + 0.02 * k, x=float(k)))
            first = await link.next_kinematics(5.0)
            await wait_until(lambda: link.kinematics().time_boot_s == 10.08, 5.0, "the stream")  # type: ignore[union-attr]
            assert link.sysid == 1 and first.pos_ned_m[0] >= 0

            stranger.send(stranger.heartbeat())
            stranger.send(stranger.position(10.1, x=999.0))
            camera = Sender(1, 100)  # own sysid and address, another component
            ap.send(camera.position(10.1, x=999.0))
            ap.send(ap.position(4e6, x=999.0))  # far-future time_boot_ms (the 4e9 ms)
            ap.send(ap.position(10.1, x=math.nan))
            ap.send(ap.position(10.12, x=5.0))
            await wait_until(
                lambda: link.counters()["time_future"] == 1 and link.counters()["non_finite"] == 1,
                5.0, "the hostile packets to be counted",
            )  # fmt: skip
            kin = await link.next_kinematics(5.0)  # not stalled by the far-future stamp
            assert (kin.time_boot_s, kin.pos_ned_m[0]) == (10.12, 5.0)
            c = link.counters()
            assert c["foreign_address"] == 2 and c["foreign_component"] == 1
            assert c["reboots"] == 0

            # the autopilot reboots: its clock starts again near zero
            for k in range(4):
                ap.send(ap.position(0.5 + 0.02 * k, x=-1.0))
            await wait_until(lambda: link.counters()["reboots"] == 1, 5.0, "the reboot")
            kin = await link.next_kinematics(5.0)  # the new timeline is followed
            assert kin.time_boot_s == pytest.approx(0.56) and kin.pos_ned_m[0] == -1.0
            assert link.counters()["time_backwards"] == 2  # the two before the third confirmed it
        finally:
            ap.close()
            stranger.close()


# ---------------------------------------------------------------- hostile input, generated

_FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=32)


@st.composite
def _hostile(draw: st.DrawFn) -> tuple[str, bytes, tuple[str, int]]:
    """(kind, datagram, source) of one packet the link must drop without effect."""
    kind = draw(
        st.sampled_from(["bytes", "address", "sysid", "component", "nan", "future", "past"])
    )
    if kind == "bytes":
        junk = draw(st.binary(min_size=1, max_size=300))
        if draw(st.booleans()):  # often starting like a MAVLink 2 frame
            junk = b"\xfd" + junk
        return kind, junk, AUTOPILOT
    sysid = draw(st.integers(2, 255)) if kind == "sysid" else 1
    compid = draw(st.integers(0, 255).filter(lambda c: c != 1)) if kind == "component" else 1
    s = Sender(sysid, compid)
    x = draw(_FLOATS)
    if kind == "nan":
        nan = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
        field = draw(st.integers(0, 5))
        values = [0.0] * 6
        values[field] = nan
        msg = s.mav.local_position_ned_encode(100_000, *values)
        return kind, s.pack(msg), AUTOPILOT
    if kind == "future":
        ms = draw(st.integers(100_000 + 10_000, 2**32 - 1))
    elif kind == "past":
        ms = draw(st.integers(0, 100_000 - 1_000))
    else:
        ms = draw(st.integers(0, 2**32 - 1))
    x = x if math.isfinite(x) else 0.0
    msg = s.mav.local_position_ned_encode(ms, x, 1.0, 2.0, 3.0, 4.0, 5.0)
    source = AUTOPILOT
    if kind == "address":
        source = (draw(st.sampled_from(["127.0.0.1", "10.0.0.5"])), draw(st.integers(1, 65535)))
        if source == AUTOPILOT:
            source = ("10.0.0.5", 1)
    return kind, s.pack(msg), source


_REASON = {
    "address": "foreign_address",
    "sysid": "foreign",
    "component": "foreign_component",
    "nan": "non_finite",
    "future": "time_future",
    "past": "time_backwards",
}


@pytest.mark.timeout(600)  # a few seconds alone; minutes on a loaded machine
@settings(
    max_examples=300, deadline=None, derandomize=True, database=None,
    suppress_health_check=[HealthCheck.too_slow],
)  # fmt: skip
@given(packets=st.lists(_hostile(), min_size=1, max_size=12), burst=st.integers(1, 2))
def test_hostile_packets_between_real_telemetry_change_nothing(
    packets: list[tuple[str, bytes, tuple[str, int]]], burst: int
) -> None:
    """Bursts of up to two hostile packets (fewer than the gate's three that confirm a new
    timeline) between real samples: every real sample is taken as it is, no hostile one ever,
    and each hostile packet is counted under its reason (or as a bad frame)."""
    link = MavlinkLink(parse_link_url("udpin://127.0.0.1:14540"), name="fuzz")  # no socket
    ap = Sender(1, 1)
    link._on_data(ap.heartbeat(), AUTOPILOT)
    t = 100.0
    link._on_data(ap.position(t, x=0.0), AUTOPILOT)
    expected = dict.fromkeys(_REASON.values(), 0)
    for start in range(0, len(packets), burst):
        bad_before = link.counters()["bad_frames"]
        for kind, data, source in packets[start : start + burst]:
            link._on_data(data, source)
            if kind in _REASON:
                expected[_REASON[kind]] += 1
        t += 0.02
        link._on_data(ap.position(t, x=t), AUTOPILOT)
        kin = link.kinematics()  # the real sample, whatever came before it
        assert kin is not None
        assert kin.time_boot_s == int(t * 1000) / 1000
        assert kin.pos_ned_m[0] == pytest.approx(t, rel=1e-6)  # float32 on the wire
        assert link.counters()["bad_frames"] >= bad_before
    counts = link.counters()
    assert {reason: counts[reason] for reason in expected} == expected
    assert counts["reboots"] == 0 and counts["clock_resyncs"] == 0


def test_the_gate_confirms_a_new_timeline_only_with_three_agreeing_samples() -> None:
    gate = TelemetryGate()
    ap = Sender(1, 1)
    from companion.mavlink.codec import MavCodec

    codec = MavCodec(0, 191)
    gate.lock((1, 1), AUTOPILOT)

    def admit(t_s: float, mono: float) -> bool:
        (msg,) = codec.decode(ap.position(t_s))
        return gate.admit(msg, mono)[0]

    assert admit(50.0, 0.0)
    assert admit(51.0, 1.0)
    assert admit(55.0, 3.0)  # a 4 s gap after 2 s of silence: an outage, accepted at once
    assert not admit(5000.0, 3.1)  # far future
    assert admit(55.1, 3.15)  # the real stream goes on, the candidate is forgotten
    assert not admit(5000.0, 3.2) and not admit(5000.02, 3.22)
    assert admit(5000.04, 3.24)  # three in a row agree: a forward resync
    assert gate.counts["clock_resyncs"] == 1 and gate.counts["time_future"] == 3
