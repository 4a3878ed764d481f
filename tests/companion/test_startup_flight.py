"""The arming gate on real processes: the emulator, a real broker, one `iapf companion` per
vehicle. A companion given another mission file, or a broker nobody can reach, and nothing
arms; every companion says why and exits 1."""

from __future__ import annotations

import asyncio
import os
import signal
import sys
from collections.abc import AsyncIterator
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.fly.merge import read_events
from companion.mavlink.codec import MavCodec
from tests.companion.conftest import Mosquitto
from tests.support import free_tcp_port, free_udp_port_range, wait_until

ROOT = Path(__file__).resolve().parents[2]
DEMO = ROOT / "missions" / "demo.yaml"
pytestmark = pytest.mark.timeout(200)


class Heartbeats(asyncio.DatagramProtocol):
    """A ground station on the emulator's GCS port: whether any vehicle was ever armed."""

    def __init__(self) -> None:
        self.codec = MavCodec(255, 190)
        self.seen: set[int] = set()
        self.armed: set[int] = set()

    def datagram_received(self, data: bytes, addr: object) -> None:
        for m in self.codec.decode(data):
            if m.get_type() == "HEARTBEAT" and m.autopilot != mavlink.MAV_AUTOPILOT_INVALID:
                self.seen.add(m.get_srcSystem())
                if m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED:
                    self.armed.add(m.get_srcSystem())


async def emulator(mission: Path, base: int, gcs: int, *extra: str) -> asyncio.subprocess.Process:
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "sim_bridge", "--mission", str(mission), "--base-port", str(base),
        "--gcs-port", str(gcs), "--speedup", "5", "--lockstep", *extra,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.DEVNULL, cwd=ROOT,
    )  # fmt: skip
    assert proc.stdout is not None
    async with asyncio.timeout(30):
        while (await proc.stdout.readline()).strip() != b"READY":
            pass
    return proc


async def companion(
    mission: Path, vid: str, port: int, broker: str, logs: Path, *extra: str
) -> asyncio.subprocess.Process:
    return await asyncio.create_subprocess_exec(
        sys.executable, "-m", "companion", "companion", "--lockstep", "--mission", str(mission),
        "--vehicle", vid, "--connect", f"udpin://127.0.0.1:{port}", "--broker", broker,
        "--log", str(logs), "--insecure", *extra,
        stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.PIPE, cwd=ROOT,
    )  # fmt: skip


@pytest.fixture
async def gcs() -> AsyncIterator[tuple[int, Heartbeats]]:
    port = free_udp_port_range(1)
    hb = Heartbeats()
    transport, _ = await asyncio.get_running_loop().create_datagram_endpoint(
        lambda: hb, local_addr=("127.0.0.1", port)
    )
    try:
        yield port, hb
    finally:
        transport.close()


def outcome(logs: Path) -> str:
    ends = [e for e in read_events(logs) if e["event"] == "end"]
    assert ends, f"no end event in {logs}"
    return str(ends[-1]["outcome"])


def commanded(logs: Path) -> list[dict[str, object]]:
    return [
        e for e in read_events(logs) if e["event"] in ("action_done", "action_failed", "arm_retry")
    ]


async def test_a_companion_on_another_mission_file_and_nobody_arms(
    tmp_path: Path, mosquitto: Mosquitto, gcs: tuple[int, Heartbeats]
) -> None:
    gcs_port, hb = gcs
    other = tmp_path / "other.yaml"
    other.write_text(DEMO.read_text().replace("target_m: [80.0", "target_m: [70.0"))
    base = free_udp_port_range(3)
    emu = await emulator(DEMO, base, gcs_port)
    procs: dict[str, asyncio.subprocess.Process] = {}
    try:
        for i, vid in enumerate(("L", "F1", "F2")):
            mission = other if vid == "F2" else DEMO
            procs[vid] = await companion(mission, vid, base + i, mosquitto.url, tmp_path / vid)
        errs = {}
        async with asyncio.timeout(120):
            for vid, p in procs.items():
                _, err = await p.communicate()
                errs[vid] = err.decode(errors="replace")
        assert {vid: p.returncode for vid, p in procs.items()} == {"L": 1, "F1": 1, "F2": 1}
        for vid in procs:
            said = outcome(tmp_path / vid)
            assert said.startswith("refused to start: "), (vid, said)
            assert "not the same mission file" in said, (vid, said)
            assert commanded(tmp_path / vid) == [], f"{vid} commanded its autopilot"
            lines = [ln for ln in errs[vid].splitlines() if "not the same mission file" in ln]
            assert lines, errs[vid]
        # the vehicles' own side: each names F2 and both digests
        said_l = outcome(tmp_path / "L")
        assert "F2 flies mission digest" in said_l
        digests = [w.rstrip(",") for w in said_l.split() if len(w.rstrip(",")) == 16]
        assert len(set(digests)) == 2, said_l
        assert "flies mission digest" in outcome(tmp_path / "F2")
        assert hb.seen == {1, 2, 3} and hb.armed == set(), "nothing armed"
    finally:
        for p in (*procs.values(), emu):
            if p.returncode is None:
                p.kill()
                await p.wait()


SOLO = """
schema_version: 1
name: solo_gate
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
vehicles:
  - {id: L, start_m: [0.0, 0.0, 10.0]}
leader: L
target_m: [25.0, 0.0, 10.0]
limits: {geofence: {min_m: [-20.0, -20.0, 2.0], max_m: [60.0, 20.0, 30.0]}}
"""


async def test_with_the_broker_unreachable_nothing_arms(
    tmp_path: Path, gcs: tuple[int, Heartbeats]
) -> None:
    gcs_port, hb = gcs
    mission = tmp_path / "solo.yaml"
    mission.write_text(SOLO)
    base = free_udp_port_range(1)
    emu = await emulator(mission, base, gcs_port)
    dead = f"mqtt://127.0.0.1:{free_tcp_port()}"  # nobody listens there
    logs = tmp_path / "L"
    comp = await companion(mission, "L", base, dead, logs, "--swarm-timeout", "10")
    try:
        async with asyncio.timeout(120):
            _, err = await comp.communicate()
        assert comp.returncode == 1
        said = outcome(logs)
        assert said == f"swarm not ready to arm in time: swarm bus not connected (broker {dead})"
        assert said in err.decode(errors="replace")
        assert commanded(logs) == []
        assert hb.seen == {1} and hb.armed == set()
    finally:
        for p in (comp, emu):
            if p.returncode is None:
                p.kill()
                await p.wait()


async def test_iapf_run_says_on_screen_that_the_broker_is_unreachable(
    tmp_path: Path, gcs: tuple[int, Heartbeats]
) -> None:
    """`iapf run --broker` at a port nobody listens on: the screen says the broker cannot be
    reached and that nothing arms without it (the companions' own words about it cannot go
    over the bus); nothing has armed when Ctrl-C ends it."""
    gcs_port, hb = gcs
    dead = f"mqtt://127.0.0.1:{free_tcp_port()}"
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "companion", "run", str(DEMO), "--broker", dead, "--no-plots",
        "--gcs-port", str(gcs_port), "--out", str(tmp_path / "run"),
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT, cwd=ROOT,
    )  # fmt: skip
    assert proc.stdout is not None
    seen: list[str] = []
    try:
        async with asyncio.timeout(60):
            while line := (await proc.stdout.readline()).decode(errors="replace"):
                seen.append(line)
                if "unreachable" in line:
                    break
        await wait_until(lambda: hb.seen == {1, 2, 3}, 30.0, "every vehicle's HEARTBEAT")
        proc.send_signal(signal.SIGINT)
        async with asyncio.timeout(60):
            rest, _ = await proc.communicate()
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
    said = "".join(seen).replace("\n", " ")
    assert f"swarm broker {dead} unreachable (" in said, said
    assert "no vehicle arms until every companion is on the bus" in said, said
    assert proc.returncode == 130, rest.decode(errors="replace")
    assert hb.armed == set()


LOW = """
schema_version: 1
name: solo_low
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
vehicles:
  - {id: L, start_m: [0.0, 0.0, 10.0]}
leader: L
target_m: [25.0, 0.0, 10.0]
tolerances: {takeoff_m: 0.5, assemble_m: 0.05}
limits: {geofence: {min_m: [-20.0, -20.0, 2.0], max_m: [60.0, 20.0, 30.0]}}
"""


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
async def test_a_take_off_that_levels_off_0_2_m_low_completes(
    tmp_path: Path, mosquitto: Mosquitto, gcs: tuple[int, Heartbeats], autopilot: str
) -> None:
    """The autopilot stops 0.2 m short of the take-off height: within tolerances.takeoff_m
    (0.5 m), far outside the assembly's 5 cm, and the take-off is done on the former."""
    gcs_port, _ = gcs
    mission = tmp_path / "low.yaml"
    mission.write_text(LOW)
    base = free_udp_port_range(1)
    emu = await emulator(
        mission, base, gcs_port, "--takeoff-short-m", "0.2", "--autopilot", autopilot
    )
    logs = tmp_path / "L"
    comp = await companion(mission, "L", base, mosquitto.url, logs)
    try:

        def phases() -> list[str]:
            return [str(e["phase"]) for e in read_events(logs) if e["event"] == "phase"]

        await wait_until(lambda: "offboard" in phases() or "land" in phases(), 90.0, "takeoff")
        assert phases()[:4] == ["healthy", "gate", "takeoff", "offboard"], phases()
        # done within the take-off's 0.5 m of the start's 10 m, where the assembly's 5 cm
        # would not be (the autopilot levels off at 9.8 m: it would never be)
        done = [e for e in read_events(logs) if e.get("phase") == "offboard"][0]
        assert 9.5 <= done["q_m"][2] < 9.95, done
    finally:
        for p in (comp, emu):
            if p.returncode is None:
                p.kill()
                await p.wait()


@pytest.mark.timeout(900)
async def test_20_percent_loss_on_iapf_run_starts_and_succeeds_or_lands_everyone(
    tmp_path: Path,
) -> None:
    """`iapf run` with every datagram lost with probability 0.2, both ways: either the mission
    starts and succeeds, or every vehicle is landed or never armed; never one hovering in the
    autopilot's hold. In lockstep, as every emulator-backed test: without it the verdict
    depended on the load (a busy machine ran the emulator at 1.6x of its 4x, and the mission
    ran into its go timeout). The bound is a hang guard only: 20 % loss runs at 0.2-0.5x real
    time on a loaded 2-core machine (the step barrier's bound, docs/companion.md)."""
    out = tmp_path / "run"
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "companion", "run", str(DEMO), "--loss", "0.2",
        "--speedup", "max", "--out", str(out), "--no-plots",
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT, cwd=ROOT,
    )  # fmt: skip
    try:
        async with asyncio.timeout(800):
            text, _ = await proc.communicate()
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
    said = text.decode(errors="replace")
    ends = {vid: outcome(out / "vehicles" / vid) for vid in ("L", "F1", "F2")}
    phases = {
        vid: [str(e["phase"]) for e in read_events(out / "vehicles" / vid) if e["event"] == "phase"]
        for vid in ends
    }
    if proc.returncode == 0:
        assert set(ends.values()) == {"success"}, said
        return
    for vid, seen in phases.items():
        flew = "takeoff" in seen
        assert not flew or seen[-2:] == ["land", "done"], (vid, seen, ends[vid])
        assert "hold" not in seen, (vid, seen)


async def test_a_companion_killed_in_its_take_off_lands_the_others(tmp_path: Path) -> None:
    """All or nothing: F2's companion dies while F2 takes off; L and F1, already on their way
    up, land (they neither hover nor go on without it). The demo flown at 40 m, so that the
    take-off (20 s simulated) outlasts the moment all three have left the gate."""
    out = tmp_path / "run"
    mission = tmp_path / "demo40.yaml"
    mission.write_text(DEMO.read_text().replace("15.0]", "40.0]"))
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "companion", "run", str(mission), "--speedup", "3",
        "--out", str(out), "--no-plots",
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT, cwd=ROOT,
    )  # fmt: skip

    def phases(vid: str) -> list[str]:
        folder = out / "vehicles" / vid
        if not (folder / "events.jsonl").exists():
            return []
        return [str(e["phase"]) for e in read_events(folder) if e["event"] == "phase"]

    try:
        await wait_until(
            lambda: all("takeoff" in phases(v) for v in ("L", "F1", "F2")), 120.0, "all taking off"
        )
        assert phases("F2")[-1] == "takeoff", ("F2 already past its take-off", phases("F2"))
        os.kill(companion_pid(proc.pid, "F2"), signal.SIGKILL)
        async with asyncio.timeout(150):
            text, _ = await proc.communicate()
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
    assert proc.returncode == 1, text.decode(errors="replace")
    for vid in ("L", "F1"):
        seen = phases(vid)
        assert "takeoff" in seen and seen[-2:] == ["land", "done"], (vid, seen)
        assert "assemble" not in seen and "hold" not in seen, (vid, seen)
        assert outcome(out / "vehicles" / vid) == "refused to start: F2 ended its start-up (lost)"


def companion_pid(run_pid: int, vehicle: str) -> int:
    for pid in Path(f"/proc/{run_pid}/task/{run_pid}/children").read_text().split():
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        if b"companion" in argv and b"--vehicle" in argv and vehicle.encode() in argv:
            return int(pid)
    raise AssertionError(f"no companion process for {vehicle} under {run_pid}")


async def test_an_autopilot_link_that_dies_is_named_and_exits_1_not_interrupted(
    tmp_path: Path, mosquitto: Mosquitto
) -> None:
    """The autopilot on TCP (ArduCopter SITL's way) goes away once its companion is connected
    (before it can arm): the companion says the link is lost, publishes it, exits 1 (not
    130)."""
    mission = tmp_path / "solo.yaml"
    mission.write_text(SOLO)
    tcp = free_tcp_port()
    emu = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "sim_bridge", "--mission", str(mission), "--autopilot", "ardupilot",
        "--base-port", str(free_udp_port_range(1)), "--tcp", str(tcp),
        "--boot-s", "600", "--ekf-origin-s", "2",  # positions at once, armable only after 600 s
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.DEVNULL, cwd=ROOT,
    )  # fmt: skip
    assert emu.stdout is not None
    logs = tmp_path / "L"
    comp = None
    try:
        async with asyncio.timeout(30):
            while (line := await emu.stdout.readline()) and line.strip() != b"READY":
                pass
        assert line.strip() == b"READY", "the emulator did not start"
        comp = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "companion", "companion", "--mission", str(mission),
            "--vehicle", "L", "--connect", f"tcpout://127.0.0.1:{tcp}", "--broker",
            mosquitto.url, "--log", str(logs), "--insecure",
            stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.PIPE, cwd=ROOT,
        )  # fmt: skip

        def connected() -> bool:
            return (logs / "events.jsonl").exists() and any(
                e["event"] == "connected" for e in read_events(logs)
            )

        await wait_until(connected, 60.0, "companion connected over TCP")
        emu.kill()
        await emu.wait()
        async with asyncio.timeout(60):
            _, err = await comp.communicate()
        said = err.decode(errors="replace")
        assert comp.returncode == 1, said
        errors = [e["error"] for e in read_events(logs) if e["event"] == "error"]
        # the peer going away reads as a closed connection, or (the companion was sending at
        # that moment: its fence upload, its parameter reads) as a reset or a broken pipe;
        # whichever the kernel says, the error names the link and says it is lost
        assert errors and f"tcpout://127.0.0.1:{tcp}" in errors[-1], errors
        assert f"link to tcpout://127.0.0.1:{tcp}" in errors[-1] and "lost" in errors[-1], errors
        assert "interrupted" not in said
    finally:
        for p in (comp, emu):
            if p is not None and p.returncode is None:
                p.kill()
                await p.wait()
