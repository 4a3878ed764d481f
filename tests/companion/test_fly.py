"""`iapf fly MISSION --fleet FLEET` against autopilots it did not start: sim_bridge emulator
processes, one per vehicle, started by the test as a field crew starts its vehicles."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import time
from collections.abc import AsyncIterator
from pathlib import Path

import numpy as np
import pytest
import yaml
from pymavlink import mavutil
from pymavlink.dialects.v20.ardupilotmega import MAVLINK_IFLAG_SIGNED

from companion.fly.merge import read_events
from companion.mavlink.codec import MavCodec
from companion.mavlink.signing import write_new_key
from tests.support import free_udp_port_range

ROOT = Path(__file__).resolve().parents[2]
DEMO = ROOT / "missions" / "demo.yaml"
IDS = ("L", "F1", "F2")
PERSONALITY = {"L": "px4", "F1": "px4", "F2": "px4"}  # see the note in write_fleet
CLOCKS_S = {"L": 0.0, "F1": 0.3, "F2": -0.15}  # each autopilot's clock ahead of UNIX time [s]


def iapf(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "companion", *args],
        capture_output=True, text=True, cwd=ROOT, timeout=60,
    )  # fmt: skip


@pytest.fixture
async def vehicles(tmp_path: Path) -> AsyncIterator[dict[str, int]]:
    """One emulator process per vehicle of the demo, each booted at that vehicle's start, in
    real time (as real autopilots run); yields each vehicle's UDP port. Vehicle i has sysid
    i + 1 as in a real fleet: its process also emulates the i vehicles before it (unused).

    MAVLink 2 signing as a field crew might have it: L's autopilot is provisioned with
    keys/L.key, F1's is not (keys/F1.key is for its companion to provision), F2 flies unsigned.
    Their clocks disagree by less than half a second (``CLOCKS_S``), as separately launched
    ArduCopter SITL instances' do, and each process's drifts as the machine's load slows it.
    """
    doc = yaml.safe_load(DEMO.read_text())
    keys = tmp_path / "keys"
    keys.mkdir()
    for vid in ("L", "F1"):
        write_new_key(keys / f"{vid}.key")
    ports: dict[str, int] = {}
    procs: list[asyncio.subprocess.Process] = []
    try:
        for i, veh in enumerate(doc["vehicles"]):
            vid = veh["id"]
            base = free_udp_port_range(i + 1)
            ports[vid] = base + i
            one = tmp_path / f"vehicle-{vid}.yaml"
            head = doc["vehicles"][: i + 1]
            one.write_text(yaml.safe_dump({"origin": doc["origin"], "vehicles": head}))
            proc = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "sim_bridge", "--mission", str(one),
                "--autopilot", PERSONALITY[vid], "--base-port", str(base),
                "--fidelity", "ideal", "--seed", str(len(procs)),
                *(["--signing-key", str(keys / "L.key")] if vid == "L" else []),
                "--clock-offsets-s", ",".join(["0"] * i + [str(CLOCKS_S[vid])]),
                stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.DEVNULL, cwd=ROOT,
            )  # fmt: skip
            procs.append(proc)
            assert proc.stdout is not None
            async with asyncio.timeout(30.0):
                while (line := await proc.stdout.readline()) and line.strip() != b"READY":
                    pass
            assert line.strip() == b"READY", f"emulator of {vid} did not start"
        yield ports
    finally:
        for proc in procs:
            if proc.returncode is None:
                proc.terminate()
            await proc.wait()


def write_fleet(tmp_path: Path, ports: dict[str, int]) -> Path:
    """The fleet file; F1 is declared an ArduCopter (recorded, not checked). An ArduCopter
    personality for F1 in its own process flew too, but under heavy machine load its
    wait_swarm sometimes never saw the others ready (emulator clocks drifting apart)."""
    fleet = tmp_path / "fleet.yaml"
    fleet.write_text(
        "fleet_version: 1\n"
        "vehicles:\n"
        f"  L: {{connect: 'udpin://127.0.0.1:{ports['L']}', autopilot: px4, "
        "signing_key: keys/L.key}\n"
        f"  F1: {{connect: 'udp:127.0.0.1:{ports['F1']}', autopilot: ardupilot, "
        "signing_key: keys/F1.key, provision: true}\n"
        f"  F2: 'udpin:127.0.0.1:{ports['F2']}'\n"
        "security: {}\n"
    )
    return fleet


@pytest.mark.timeout(300)
async def test_iapf_fly_flies_a_fleet_of_separately_started_autopilots(
    tmp_path: Path, vehicles: dict[str, int]
) -> None:
    fleet = write_fleet(tmp_path, vehicles)
    out = tmp_path / "run"
    gcs_port = free_udp_port_range(1)
    heartbeats: set[int] = set()
    clocks: dict[int, list[float]] = {}  # per sysid: its SYSTEM_TIME minus ours, as it came
    codec = MavCodec(255, 190)

    class Gcs(asyncio.DatagramProtocol):  # a ground station listening like QGroundControl
        def datagram_received(self, data: bytes, addr: object) -> None:
            for m in codec.decode(data):
                if m.get_type() == "HEARTBEAT":
                    heartbeats.add(m.get_srcSystem())
                elif m.get_type() == "SYSTEM_TIME" and m.time_unix_usec > 0:
                    ahead = m.time_unix_usec / 1e6 - time.time()
                    clocks.setdefault(m.get_srcSystem(), []).append(ahead)

    loop = asyncio.get_running_loop()
    gcs, _ = await loop.create_datagram_endpoint(Gcs, local_addr=("127.0.0.1", gcs_port))
    try:
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "companion", "fly", str(DEMO), "--fleet", str(fleet),
            "--out", str(out), "--no-plots", "--gcs", f"udpout://127.0.0.1:{gcs_port}",
            # F1 is declared an ArduCopter on purpose (write_fleet): preflight would refuse it
            "--skip-preflight",
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT, cwd=ROOT,
        )  # fmt: skip
        async with asyncio.timeout(280.0):
            text, _ = await proc.communicate()
    finally:
        gcs.close()
    assert heartbeats == {1, 2, 3}, "the GCS saw every vehicle"
    said = text.decode(errors="replace")
    assert proc.returncode == 0, said
    assert "swarm broker: mqtt://127.0.0.1:" in said and "success" in said
    summary = json.loads((out / "summary.json").read_text())
    assert summary["producer"] == "iapf fly" and summary["reached"] is True
    assert summary["stop_reason"] == "success" and summary["collisions"] == 0
    assert summary["min_separation_all_phases_m"] > 4.0, "the clocks' difference was taken out"
    record = json.loads((out / "run.json").read_text())
    assert record["sim"] == "fleet" and record["fleet_autopilots"]["F1"] == "ardupilot"
    assert "emulator.log" not in {p.name for p in out.iterdir()}, "it started no vehicle"
    for sysid, vid in enumerate(IDS, start=1):
        ends = [e for e in read_events(out / "vehicles" / vid) if e["event"] == "end"]
        assert ends and ends[-1]["outcome"] == "success", vid
        log = mavutil.mavlink_connection(str(out / "vehicles" / vid / "mavlink.tlog"))
        seen: set[tuple[str, int]] = set()
        signed: list[bool] = []  # each LOCAL_POSITION_NED's signature flag, as it came
        while (m := log.recv_match()) is not None:
            seen.add((m.get_type(), m.get_srcSystem()))
            if m.get_type() == "LOCAL_POSITION_NED":
                signed.append(bool(m.get_header().incompat_flags & MAVLINK_IFLAG_SIGNED))
        log.close()
        assert ("HEARTBEAT", sysid) in seen and ("LOCAL_POSITION_NED", sysid) in seen, vid
        assert any(t == "SET_POSITION_TARGET_LOCAL_NED" for t, _ in seen), vid  # ours
        # the fleet's signing: L signed throughout, F1 signed once provisioned, F2 never
        if vid == "L":
            assert all(signed), vid
        elif vid == "F1":
            assert signed[-1] and signed.count(True) > 0.9 * len(signed), vid
        else:
            assert not any(signed), vid
    assert record["fleet_signing_keys"].keys() == {"L", "F1"}
    # each companion measured its neighbours' clocks as they were (set apart, and drifting
    # apart as the load slows each emulator process), over its last 10 s
    truth = {vid: float(np.median(clocks[i][-10:])) for i, vid in enumerate(IDS, start=1)}
    # how far each clock moved within that window: an emulator process that falls behind on a
    # busy machine slips its clock, and this GCS's window and the companion's are not the same
    # 10 s (one CI run with two CPU hogs: 0.15 s apart, its clocks 0.7-1.6 s behind ours)
    moved = {vid: float(np.ptp(clocks[i][-10:])) for i, vid in enumerate(IDS, start=1)}
    for vid in IDS:
        end = [e for e in read_events(out / "vehicles" / vid) if e["event"] == "end"][-1]
        measured = end["counters"]["clocks_s"]
        for other, diff in measured.items():
            tol = 0.1 + moved[other] + moved[vid]
            assert diff == pytest.approx(truth[other] - truth[vid], abs=tol), (vid, other, truth)
    assert record["mavlink_signing"] == ["F1", "L"]


def test_a_bad_fleet_file_gets_one_line_per_problem_and_exit_2(tmp_path: Path) -> None:
    fleet = tmp_path / "fleet.yaml"
    fleet.write_text(
        "fleet_version: 1\nbroker: localhost\n"
        "vehicles:\n  L: {connect: 'udp://:14540'}\n  X9: 'udpin://0.0.0.0:14541'\n"
        "  F1: {connect: 'udpin://0.0.0.0:14542', autopilot: inav}\n"
    )
    r = iapf("fly", str(DEMO), "--fleet", str(fleet))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert all(line.startswith(f"{fleet}: ") for line in lines), lines
    text = "\n".join(lines)
    assert "vehicles.F1.autopilot: expected 'px4' or 'ardupilot'" in text
    fleet.write_text(fleet.read_text().replace(", autopilot: inav", ""))
    r = iapf("fly", str(DEMO), "--fleet", str(fleet))
    text = r.stderr
    assert r.returncode == 2
    assert "broker: broker URL 'localhost'" in text
    assert "vehicles.L.connect: connection URL 'udp://:14540'" in text
    assert "no connection for F2 of mission demo" in text
    assert "vehicles: X9 not in mission demo" in text
    assert len(text.strip().splitlines()) == 4


def test_fleet_signing_keys_are_checked_and_mavsdk_cannot_sign(tmp_path: Path) -> None:
    fleet = tmp_path / "fleet.yaml"
    (tmp_path / "keys").mkdir()
    write_new_key(tmp_path / "keys" / "L.key")
    (tmp_path / "keys" / "F1.key").write_text("not a key\n")
    fleet.write_text(
        "fleet_version: 1\nvehicles:\n"
        "  L: {connect: 'udpin://0.0.0.0:14540', signing_key: keys/L.key}\n"
        "  F1: {connect: 'udpin://0.0.0.0:14541', signing_key: keys/F1.key}\n"
        "  F2: {connect: 'udpin://0.0.0.0:14542', provision: true}\n"
    )
    r = iapf("fly", str(DEMO), "--fleet", str(fleet))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert lines == [
        f"{fleet}: vehicles.F2.provision: needs a signing_key to send",
        f"{fleet}: vehicles.F1.signing_key: {tmp_path / 'keys' / 'F1.key'}: expected 32 "
        "bytes, or 64 hex digits (write one with `iapf signing-key --out FILE`)",
    ], lines
    # a signed fleet and --link mavsdk: refused before anything starts, in one line
    fleet.write_text(
        "fleet_version: 1\nvehicles:\n"
        "  L: {connect: 'udpin://0.0.0.0:14540', signing_key: keys/L.key}\n"
        "  F1: 'udpin://0.0.0.0:14541'\n  F2: 'udpin://0.0.0.0:14542'\n"
    )
    r = iapf("fly", str(DEMO), "--fleet", str(fleet), "--link", "mavsdk",
             "--out", str(tmp_path / "run"))  # fmt: skip
    assert r.returncode == 2
    assert r.stderr.strip() == (
        "iapf fly: --link mavsdk cannot sign (MAVSDK's Python binding has no signing API): "
        "the fleet signs L (use --link pymavlink, or drop their signing_key)"
    )


def test_the_fleet_security_block_is_checked_and_read(tmp_path: Path) -> None:
    """security: keys (a folder from `iapf security keys`), insecure, the broker's TLS files;
    each wrong field is one line naming it; a good block reaches the run (its record)."""
    from companion.fly.fleet import load_fleet
    from companion.mission import load_mission
    from companion.security.keys import generate

    vehicles = (
        "vehicles:\n  L: 'udpin://0.0.0.0:14540'\n  F1: 'udpin://0.0.0.0:14541'\n"
        "  F2: 'udpin://0.0.0.0:14542'\n"
    )
    fleet = tmp_path / "fleet.yaml"
    fleet.write_text(
        "fleet_version: 1\n" + vehicles
        + "security: {keys: nokeys, insecure: true, broker_ca: ca.pem, signing: on}\n"
    )  # fmt: skip
    r = iapf("fly", str(DEMO), "--fleet", str(fleet))
    assert r.returncode == 2 and r.stderr.strip() == f"{fleet}: security.signing: unknown field"
    fleet.write_text(fleet.read_text().replace(", signing: on", ""))
    r = iapf("fly", str(DEMO), "--fleet", str(fleet))
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        f"{fleet}: security: insecure: true does not go with keys",
        f"{fleet}: security.keys: {tmp_path / 'nokeys'}: no swarm.keys there (expected a "
        "folder written by `iapf security keys`)",
        f"{fleet}: security.broker_ca: {tmp_path / 'ca.pem'}: no such file",
    ]
    generate(("L", "F1", "F2"), tmp_path / "keys", mission="demo")
    fleet.write_text("fleet_version: 1\n" + vehicles + "security: {keys: keys}\n")
    got = load_fleet(fleet, load_mission(DEMO)).security
    assert got.path("keys", tmp_path) == tmp_path / "keys" and not got.insecure
    # TLS files without a broker of the fleet's: the broker started here is plain
    (tmp_path / "ca.pem").write_text("-----BEGIN CERTIFICATE-----\n")
    fleet.write_text("fleet_version: 1\n" + vehicles + "security: {broker_ca: ca.pem}\n")
    r = iapf("fly", str(DEMO), "--fleet", str(fleet))
    assert r.returncode == 2 and r.stderr.strip().startswith("iapf fly: --broker-* options")


def test_fleet_files_are_read_as_hostile_input(tmp_path: Path) -> None:
    fleet = tmp_path / "fleet.yaml"
    bomb = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{c}: &{c} [*{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}]\n"
        for p, c in zip("abcdefgh", "bcdefghi", strict=True)
    )
    fleet.write_text(bomb)
    r = iapf("fly", str(DEMO), "--fleet", str(fleet))
    assert r.returncode == 2
    assert r.stderr.strip() == (
        f"{fleet}: line 2, column 8: YAML aliases (*a) are not allowed in fleet files "
        "(write the value out)"
    )
