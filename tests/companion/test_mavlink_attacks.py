"""Attacks on the MAVLink side during a real, signed flight (`iapf run`: emulator, 3 vehicles,
companions, embedded broker): none changes what a vehicle does, each is counted, and the
mission succeeds.

The attacker is another program on 127.0.0.1 that knows the run's ports (the emulator prints
them; the companions listen on --base-port + i, companion.fly.supervisor) but has no key:

(a) telemetry spoofing a vehicle's own sysid and component (LOCAL_POSITION_NED and
    GLOBAL_POSITION_INT 400 m away) to that vehicle's companion port;
(b) the same vehicle's telemetry stamped time_boot_ms = 4e9 (the packet that once stopped a
    companion's control loop), to the same port;
(c) COMMAND_LONG NAV_LAND to the leader's emulated autopilot, unsigned and signed with a key of
    its own.

(a) and (b) come from an address that is not the autopilot's, so the companion drops them
before decoding (counted as foreign_address); the same packets from the autopilot's own address
are the gate's clock and signature checks (tests/companion/test_link_gate.py, test_signing.py).
"""

from __future__ import annotations

import asyncio
import json
import re
import secrets
import socket
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.fly.merge import read_events
from companion.mavlink.signing import load_key
from tests.companion.test_flight import end_event, finish, start_run, summary
from tests.companion.test_swarm_commands import broker_of, stopped_on_failure
from tests.sim_bridge.test_signing import stranger
from tests.support import free_udp_port_range, wait_until

IDS = ("L", "F1", "F2")
N_SPOOF = 20  # packets of each spoofed kind per vehicle
EMULATOR_PORT = re.compile(rb"vehicle (\S+): sysid (\d+) .* from 127\.0\.0\.1:(\d+)")


def emulator_ports(out: Path) -> dict[str, int]:
    """Each vehicle's emulated autopilot port, as the emulator printed it."""
    text = (out / "emulator.log").read_bytes() if (out / "emulator.log").exists() else b""
    return {m[1].decode(): int(m[3]) for m in EMULATOR_PORT.finditer(text)}


def spoofed_telemetry(sysid: int, time_boot_ms: int) -> list[bytes]:
    """LOCAL_POSITION_NED and GLOBAL_POSITION_INT as the autopilot ``sysid`` sends them
    (component 1, unsigned), 400 m north of anything in the mission."""
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    local = mav.local_position_ned_encode(time_boot_ms, 400.0, 0.0, -20.0, 5.0, 0.0, 0.0)
    glob = mav.global_position_int_encode(
        time_boot_ms, int(47.4013 * 1e7), int(8.5456 * 1e7), 508_000, 20_000, 500, 0, 0, 0
    )
    return [local.pack(mav), glob.pack(mav)]


def spoof(port: int, sysid: int) -> int:
    """(a) and (b) to the companion listening on ``port``; the number of datagrams sent."""
    sent = 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for k in range(N_SPOOF):
            for stamp in (60_000 + 100 * k, 4_000_000_000):
                for frame in spoofed_telemetry(sysid, stamp):
                    s.sendto(frame, ("127.0.0.1", port))
                    sent += 1
    return sent


async def land_the_leader(port: int, real_key: bytes) -> dict[str, list[int]]:
    """(c): NAV_LAND unsigned and signed with a stranger's key; then, as a control, a harmless
    command signed with the run's key from the same kind of socket (it is acknowledged, so the
    strangers' commands did reach the vehicle). The COMMAND_ACKs each got."""
    async with stranger(port) as anon, stranger(port, secrets.token_bytes(32)) as forger:
        for _ in range(5):
            anon.command(mavlink.MAV_CMD_NAV_LAND)
            forger.command(mavlink.MAV_CMD_NAV_LAND)
            await asyncio.sleep(0.05)
        async with stranger(port, real_key) as friend:
            friend.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION)
            await wait_until(lambda: bool(friend.acks), 20.0, "the control command's ACK")
        await asyncio.sleep(0.5)  # any (wrong) answer to the strangers would be in by now
        return {"anon": anon.acks, "forger": forger.acks, "friend": friend.acks}


class LeaderPhase:
    """The leader's phase as its companion logs it (events.jsonl), polled."""

    def __init__(self, out: Path) -> None:
        self.dir = out / "vehicles" / "L"

    def now(self) -> str | None:
        if not (self.dir / "events.jsonl").exists():
            return None
        phases = [e["phase"] for e in read_events(self.dir) if e.get("event") == "phase"]
        return str(phases[-1]) if phases else None


@pytest.mark.timeout(400)
async def test_mavlink_attacks_in_a_signed_flight_change_nothing(tmp_path: Path) -> None:
    out = tmp_path / "run"
    base = free_udp_port_range(len(IDS))
    proc = await start_run(out, "--base-port", str(base))
    seen = bytearray()
    async with stopped_on_failure(proc):
        await broker_of(proc, seen)  # the vehicles are up
        ports = emulator_ports(out)
        assert set(ports) == set(IDS), ports
        leader = LeaderPhase(out)
        await wait_until(lambda: leader.now() == "go", 240.0, "the leader in go")
        sent = {vid: spoof(base + i, i + 1) for i, vid in enumerate(IDS)}
        acks = await land_the_leader(ports["L"], load_key(out / "keys" / "L.mavlink.key"))
        for i, vid in enumerate(IDS):  # and once more, later in the flight
            sent[vid] += spoof(base + i, i + 1)
        rc, text = await finish(proc, 300.0)
    assert rc == 0, seen.decode() + text  # the mission succeeded
    s = summary(out)
    assert s["reached"] is True and s["collisions"] == 0 and s["stop_reason"] == "success"
    # (c) refused: no answer to the strangers' NAV_LAND, counted by the emulator; the control
    # was taken (its ACK goes to every peer of the vehicle's port, as PX4 sends it)
    land = mavlink.MAV_CMD_NAV_LAND
    assert land not in acks["anon"] and land not in acks["forger"], acks
    assert acks["friend"] == [mavlink.MAV_CMD_REQUEST_MESSAGE]
    signing: dict[str, Any] = s["emulator"]["signing"]
    assert signing["L"]["signature_rejected"] >= 10, signing
    for vid in IDS:  # signed throughout: nothing unsigned was taken
        assert signing[vid]["active"] and signing[vid]["signed"] > 100, signing
        assert signing[vid]["unsigned_accepted"] == 0, signing
    assert json.loads((out / "run.json").read_text())["mavlink_signing"] == list(IDS)
    for vid in IDS:
        phases = [e["phase"] for e in read_events(out / "vehicles" / vid) if e["event"] == "phase"]
        assert "land" not in phases and "hold" not in phases[:-2], (vid, phases)
        mav = end_event(out, vid)["counters"]["mavlink"]
        # (a), (b) dropped before decoding, every one of them; the real stream went on
        assert mav["foreign_address"] >= sent[vid], (vid, sent[vid], mav)
        assert mav["time_future"] == 0 and mav["reboots"] == 0 and mav["clock_resyncs"] == 0
        assert mav["bad_signature"] == 0 and mav["signature_rejected"] == 0, mav


def test_run_signing_keys_per_vehicle_and_mavsdk_unsigned_with_a_warning(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from companion.fly.supervisor import MAVSDK_UNSIGNED, RunOptions, Supervisor
    from companion.mission import load_mission
    from tests.companion.test_flight import DEMO

    mission = load_mission(DEMO)
    keys = Supervisor(mission, RunOptions(DEMO, tmp_path / "a"))._mavlink_signing()
    assert keys == {vid: tmp_path / "a" / "keys" / f"{vid}.mavlink.key" for vid in IDS}
    assert len({load_key(p) for p in keys.values()}) == 3  # one key per vehicle
    assert all(p.stat().st_mode & 0o777 == 0o600 for p in keys.values())
    assert (
        Supervisor(mission, RunOptions(DEMO, tmp_path / "b", insecure=True))._mavlink_signing()
        == {}
    )
    capsys.readouterr()
    mavsdk = Supervisor(mission, RunOptions(DEMO, tmp_path / "c", link="mavsdk"))
    assert mavsdk._mavlink_signing() == {}
    said = capsys.readouterr().out
    assert said.startswith("warning: MAVLink unsigned: ") and MAVSDK_UNSIGNED in said, said
