"""End to end: `iapf run` = broker + real emulator subprocess + one companion process per vehicle.

Real loopback UDP, real brokers (embedded amqtt, mosquitto), faults injected from outside:
a companion killed mid-flight, the broker restarted mid-flight, garbage on both links.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import signal
import socket
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import aiomqtt
import numpy as np
import pytest
from pymavlink import mavutil

from companion.errors import MalformedMessage
from companion.fly.log import load_samples
from companion.fly.merge import read_events
from companion.mavlink.codec import MavCodec
from companion.mavlink.flavour import Flavour
from companion.security.envelope import split
from companion.swarm.bus import parse_broker_url
from companion.swarm.codec import decode_state, decode_status
from companion.swarm.topics import Topics
from tests.companion.conftest import Mosquitto
from tests.support import free_udp_port_range, wait_until

ROOT = Path(__file__).resolve().parents[2]
DEMO = ROOT / "missions" / "demo.yaml"
# a ceiling: the runs are in lockstep, so a busy machine makes them slower, never different
SPEEDUP = "8"
# whole flights in lockstep take what the machine gives them (about 1-2x real time on 2 cores)
pytestmark = pytest.mark.timeout(400)
GO_WAIT_S = 240.0  # wall s until a vehicle is in go (boot, takeoff, assembly at lockstep speed)
_STARTED: list[asyncio.subprocess.Process] = []


@pytest.fixture(autouse=True)
def _no_run_outlives_its_test() -> Iterator[None]:
    """A test that fails while its `iapf run` flies kills it (its children die with it):
    a run left flying would share the next test's broker under the same client ids."""
    yield
    while _STARTED:
        proc = _STARTED.pop()
        if proc.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                proc.kill()


async def start_run(out: Path, *extra: str) -> asyncio.subprocess.Process:
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "companion", "run", str(DEMO), "--speedup", SPEEDUP,
        "--out", str(out), "--no-plots", *extra,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT, cwd=ROOT,
    )  # fmt: skip
    _STARTED.append(proc)
    return proc


async def finish(proc: asyncio.subprocess.Process, timeout_s: float = 300.0) -> tuple[int, str]:
    async with asyncio.timeout(timeout_s):
        out, _ = await proc.communicate()
    assert proc.returncode is not None
    return proc.returncode, out.decode(errors="replace")


def summary(out: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads((out / "summary.json").read_text())
    return data


def end_event(out: Path, vid: str) -> dict[str, Any]:
    ends = [e for e in read_events(out / "vehicles" / vid) if e["event"] == "end"]
    assert ends, f"{vid} wrote no end event"
    return ends[-1]


class Watch:
    """A bus observer: every vehicle's latest status."""

    def __init__(self, url: str) -> None:
        self.url = parse_broker_url(url)
        self.status: dict[str, Any] = {}
        self.state_t: dict[str, float] = {}  # newest state time of each vehicle (swarm clock)
        self.topics = Topics("demo")

    async def run(self) -> None:
        while True:
            try:
                async with aiomqtt.Client(self.url.host, self.url.port) as c:
                    await c.subscribe(self.topics.all_status, qos=1)
                    await c.subscribe(self.topics.all_state, qos=0)
                    async for m in c.messages:
                        parsed = self.topics.parse(str(m.topic))
                        if not (parsed and isinstance(m.payload, bytes) and m.payload):
                            continue
                        # an observer: the signature is the companions' to check; the attack
                        # and garbage tests' payloads are skipped
                        if parsed[1] == "status":
                            with contextlib.suppress(MalformedMessage):
                                self.status[parsed[0]] = decode_status(split(m.payload)[0])
                        else:
                            with contextlib.suppress(MalformedMessage):
                                st = decode_state(split(m.payload)[0])
                                t = max(self.state_t.get(parsed[0], 0.0), st.t_s)
                                self.state_t[parsed[0]] = t
            except aiomqtt.MqttError:
                await asyncio.sleep(0.2)

    def phase(self, vid: str) -> str | None:
        s = self.status.get(vid)
        return s.phase if s is not None else None


def children_of(pid: int) -> list[int]:
    return [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"


def companion_pid(run_pid: int, vehicle: str) -> int:
    kids = Path(f"/proc/{run_pid}/task/{run_pid}/children").read_text().split()
    for pid in kids:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        if b"companion" in argv and vehicle.encode() in argv and b"--vehicle" in argv:
            return int(pid)
    raise AssertionError(f"no companion process for {vehicle} under {run_pid}")


async def test_demo_flies_end_to_end_px4_embedded_broker(tmp_path: Path) -> None:
    out = tmp_path / "run"
    rc, text = await finish(await start_run(out))
    assert rc == 0, text
    s = summary(out)
    assert s["reached"] is True and s["collisions"] == 0
    # the arrival rule (followers within 0.5 m of their slots) holds on the merged logs too;
    # the last sample is 1 s later, on two PX4 estimates that each wander 0.25 m (1 sigma,
    # sim_bridge.firmware.PX4_ESTIMATOR, as EKF2 in SIH): 0.39-0.50 m in three flights
    assert s["arrival_on_logs"]["reached"] is True
    assert s["final_tracking_error_m"] < 2 * 0.5
    for key in ("time_to_goal_s", "path_length_m", "min_separation_m", "min_clearance_m",
                "max_tracking_error_m", "escape_activations", "sim_time_s", "wall_time_s"):  # fmt: skip
        assert key in s
    # the emulator's true positions, boot to exit, beside the estimates the companions logged
    truth = s["truth"]
    assert truth["collisions"] == 0 and truth["samples"] > 300 and truth["from_s"] == 0.0
    assert truth["min_separation_m"] == pytest.approx(s["min_separation_all_phases_m"], abs=1.0)
    assert truth["min_clearance_m"] == pytest.approx(s["min_clearance_m"], abs=1.0)
    for vid in ("L", "F1", "F2"):
        end = end_event(out, vid)
        assert end["outcome"] == "success"
        assert end["counters"]["ticks"] > 100
        assert (out / "vehicles" / vid / "samples.npz").exists()


async def test_ardupilot_through_mosquitto_with_garbage_on_the_links(
    tmp_path: Path, mosquitto: Mosquitto
) -> None:
    out = tmp_path / "run"
    gcs = free_udp_port_range(1)
    # clocks that disagree by less than 0.5 s, as ArduCopter SITL instances launched in one
    # second do: one direction cannot tell that from delay, both directions can
    proc = await start_run(
        out, "--broker", mosquitto.url, "--autopilot", "ardupilot", "--gcs-port", str(gcs),
        "--clock-offsets-s", "0,0.3,-0.15",
    )  # fmt: skip
    watch = Watch(mosquitto.url)
    async with asyncio.TaskGroup() as tg:
        w = tg.create_task(watch.run())
        await wait_until(lambda: watch.phase("L") == "go", GO_WAIT_S, "leader in go")
        # garbage on the bus (the leader's state topic) and on every vehicle's MAVLink port
        async with aiomqtt.Client("127.0.0.1", mosquitto.port) as raw:
            for _ in range(20):
                await raw.publish("iapf/demo/L/state", b"\xde\xad garbage", qos=0)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            base = _base_port(out)
            for _ in range(50):
                for i in range(3):
                    s.sendto(os.urandom(40), ("127.0.0.1", base + i))
        rc, text = await finish(proc)
        w.cancel()
    assert rc == 0, text
    assert summary(out)["reached"] is True and summary(out)["collisions"] == 0
    for vid in ("F1", "F2"):
        assert end_event(out, vid)["counters"]["bus"]["malformed"] >= 1, vid
    clocks = {v: end_event(out, v)["counters"]["clocks_s"] for v in ("L", "F1", "F2")}
    for me, them, diff in (("L", "F1", 0.3), ("F1", "F2", -0.45), ("F2", "L", 0.15)):
        assert clocks[me][them] == pytest.approx(diff, abs=0.05), (me, clocks)
    # the garbage came from another address than each autopilot's: dropped before decoding
    bad = sum(
        end_event(out, v)["counters"]["mavlink"]["foreign_address"] for v in ("L", "F1", "F2")
    )
    assert bad >= 50


def _base_port(out: Path) -> int:
    first = [e for e in read_events(out / "vehicles" / "L") if e["event"] == "start"][0]
    return int(str(first["connect"]).rsplit(":", 1)[1])


async def test_killed_companion_leaves_its_vehicle_in_failsafe_and_the_swarm_goes_on(
    tmp_path: Path, mosquitto: Mosquitto
) -> None:
    out = tmp_path / "run"
    gcs = free_udp_port_range(1)
    modes: dict[int, str] = {}
    codec = MavCodec(255, 190)
    px4 = Flavour("px4")

    class Gcs(asyncio.DatagramProtocol):
        def datagram_received(self, data: bytes, addr: Any) -> None:
            for m in codec.decode(data):
                if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                    modes[m.get_srcSystem()] = px4.mode_name(m.custom_mode)

    loop = asyncio.get_running_loop()
    tr, _ = await loop.create_datagram_endpoint(Gcs, local_addr=("127.0.0.1", gcs))
    proc = await start_run(out, "--broker", mosquitto.url, "--gcs-port", str(gcs))
    watch = Watch(mosquitto.url)
    try:
        async with asyncio.TaskGroup() as tg:
            w = tg.create_task(watch.run())
            await wait_until(lambda: watch.phase("F2") == "go", GO_WAIT_S, "F2 in go")
            assert modes.get(3) == "OFFBOARD"
            os.kill(companion_pid(proc.pid, "F2"), signal.SIGKILL)
            await wait_until(
                lambda: (s := watch.status.get("F2")) is not None and not s.online,
                20.0, "F2's last-will",
            )  # fmt: skip
            await wait_until(
                lambda: modes.get(3) == "AUTO.LOITER", 20.0, "F2 vehicle failsafe hold"
            )
            rc, text = await finish(proc)
            w.cancel()
    finally:
        tr.close()
    assert rc == 1, "a killed companion makes the run fail"
    assert watch.status["F2"].detail == "lost"
    for vid in ("L", "F1"):
        assert end_event(out, vid)["outcome"] == "success", text
        lost = [e for e in read_events(out / "vehicles" / vid) if e["event"] == "vehicle_lost"]
        assert lost and lost[0]["vehicle"] == "F2"


async def test_broker_restart_mid_flight_is_rejoined(tmp_path: Path, mosquitto: Mosquitto) -> None:
    out = tmp_path / "run"
    proc = await start_run(out, "--broker", mosquitto.url)
    watch = Watch(mosquitto.url)
    async with asyncio.TaskGroup() as tg:
        w = tg.create_task(watch.run())
        await wait_until(lambda: watch.phase("L") == "go", GO_WAIT_S, "leader in go")
        await asyncio.to_thread(mosquitto.stop)
        await asyncio.to_thread(mosquitto.start)
        rc, text = await finish(proc)
        w.cancel()
    assert rc == 0, text
    for vid in ("L", "F1", "F2"):
        bus = end_event(out, vid)["counters"]["bus"]
        assert bus["connects"] >= 2 and bus["disconnects"] >= 1, (vid, bus)


async def test_link_mavsdk_flies_the_demo_on_px4(tmp_path: Path) -> None:
    out = tmp_path / "run"
    rc, text = await finish(await start_run(out, "--link", "mavsdk"))
    assert rc == 0, text
    assert summary(out)["reached"] is True
    for vid in ("L", "F1", "F2"):
        end = end_event(out, vid)
        assert end["outcome"] == "success"
        assert end["counters"]["mavlink"]["setpoints"] > 100
        assert end["counters"]["mavlink"]["tlog_unencodable"] == 0
        # the tlog holds what the link read and sent through mavlink_direct, re-encoded
        log = mavutil.mavlink_connection(str(out / "vehicles" / vid / "mavlink.tlog"))
        kinds: dict[tuple[str, int], int] = {}
        while (m := log.recv_match()) is not None:
            key = (m.get_type(), m.get_srcComponent())
            kinds[key] = kinds.get(key, 0) + 1
        log.close()
        assert kinds.get(("LOCAL_POSITION_NED", 1), 0) > 100, kinds
        assert kinds.get(("SET_POSITION_TARGET_LOCAL_NED", 195), 0) > 100, kinds
        assert kinds.get(("SYSTEM_TIME", 1), 0) > 0, kinds


async def test_sigint_holds_every_vehicle_stops_children_and_flushes_logs(tmp_path: Path) -> None:
    out = tmp_path / "run"
    gcs = free_udp_port_range(1)
    modes: dict[int, str] = {}
    codec = MavCodec(255, 190)
    px4 = Flavour("px4")

    class Gcs(asyncio.DatagramProtocol):
        def datagram_received(self, data: bytes, addr: Any) -> None:
            for m in codec.decode(data):
                if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                    modes[m.get_srcSystem()] = px4.mode_name(m.custom_mode)

    loop = asyncio.get_running_loop()
    tr, _ = await loop.create_datagram_endpoint(Gcs, local_addr=("127.0.0.1", gcs))
    try:
        proc = await start_run(out, "--gcs-port", str(gcs))
        await wait_until(
            lambda: all(modes.get(s) == "OFFBOARD" for s in (1, 2, 3)), 60.0, "all in OFFBOARD"
        )
        # in go, at speed: each companion stops its vehicle under the law before the hold
        await wait_until(
            lambda: any(e["event"] == "phase" and e["phase"] == "go"
                        for e in read_events(out / "vehicles" / "L")),
            GO_WAIT_S, "leader in go",
        )  # fmt: skip
        kids = children_of(proc.pid)
        proc.send_signal(signal.SIGINT)
        rc, text = await finish(proc, 60.0)
        await wait_until(
            lambda: all(modes.get(s) == "AUTO.LOITER" for s in (1, 2, 3)), 10.0, "all holding"
        )
    finally:
        tr.close()
    assert rc == 130, text
    assert "interrupted" in text and "FAILED" not in text
    assert len(kids) == 5  # broker, emulator, three companions
    assert not any(alive(pid) for pid in kids), "every child process stopped"
    assert summary(out)["truth"]["collisions"] == 0
    for vid in ("L", "F1", "F2"):
        events = read_events(out / "vehicles" / vid)
        stop = next(e for e in events if e["event"] == "safe_stop")
        assert stop["under_law"] and stop["action"] == "hold", (vid, stop)
        stopped = next(e for e in events if e["event"] == "stopped")
        assert stopped["then"] == "hold", (vid, stopped)
        assert events[-1]["event"] == "end" and events[-1]["outcome"] == "interrupted"
        assert (out / "vehicles" / vid / "samples.npz").stat().st_size > 0


async def test_swarm_land_command_lands_every_vehicle(tmp_path: Path, mosquitto: Mosquitto) -> None:
    out = tmp_path / "run"
    proc = await start_run(out, "--broker", mosquitto.url)
    watch = Watch(mosquitto.url)
    async with asyncio.TaskGroup() as tg:
        w = tg.create_task(watch.run())
        await wait_until(lambda: watch.phase("L") == "go", GO_WAIT_S, "leader in go")
        # the operator's signed command, with the key `iapf run` made in the run folder
        op = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "companion", "security", "command", str(DEMO), "land",
            "--broker", mosquitto.url, "--keys", str(out / "keys"), cwd=ROOT,
        )  # fmt: skip
        assert await op.wait() == 0
        rc, text = await finish(proc)
        w.cancel()
    assert rc == 1, text  # the mission was not completed
    for vid in ("L", "F1", "F2"):
        events = read_events(out / "vehicles" / vid)
        phases = [e["phase"] for e in events if e["event"] == "phase"]
        assert "land" in phases and phases[-1] == "done", (vid, phases)
        assert end_event(out, vid)["outcome"] == "swarm command land"
    assert summary(out)["stop_reason"] == "swarm command land"


async def test_obstructed_slot_arrives_on_the_stack_as_in_the_ideal_model(tmp_path: Path) -> None:
    """A ball 2 m from F1's final slot holds it ~3.3 m off: the companions apply the core's one
    arrival rule (companion.core.arrival, as `iapf simulate` does: F1 sits between its slot and
    the nearest point the ball lets it reach) and end the mission as arrived instead of waiting
    for a slot they cannot reach; the leader holds the target (near it the formation's pull
    fades, its short-range push does not); the report gives the true residual error and why.
    (The merged report re-checks arrival on the last samples; with followers creeping at the
    goal-speed threshold the two verdicts can still differ, so the exit status is not asserted.)
    """
    import yaml

    from tests.core.helpers import mission_dict

    d = mission_dict(
        name="obstructed",
        obstacles={"balls": [{"center_m": [91.34, -11.0, 30.0], "radius_m": 4.0}]},
        limits={"v_max_m_s": 5.0},
    )
    mission = tmp_path / "obstructed.yaml"
    mission.write_text(yaml.safe_dump(d, sort_keys=False))
    out = tmp_path / "run"
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "companion", "run", str(mission), "--speedup", SPEEDUP,
        "--out", str(out), "--no-plots", "--fidelity", "ideal",
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT, cwd=ROOT,
    )  # fmt: skip
    _STARTED.append(proc)
    rc, text = await finish(proc)
    assert rc in (0, 1), text
    s = summary(out)
    assert s["collisions"] == 0
    assert s["final_distance_to_target_m"] <= 1.0  # the leader at the target, not displaced
    assert "F1" in s["obstructed_slots"] and not s["strict_reached"]
    (held,) = s["obstructed"]
    assert held["vehicle"] == "F1" and held["residual_m"] <= held["allowed_m"] + 0.5
    assert 1.0 < s["final_tracking_error_m"] < 4.0  # the true residual, not hidden
    for vid in ("L", "F1", "F2"):
        assert end_event(out, vid)["outcome"] == "success"


LINE = """
schema_version: 1
name: line
description: Three vehicles in file; the middle one is killed and must be flown round.
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
vehicles:
  - {id: L,  start_m: [0.0, 0.0, 12.0]}
  - {id: F1, start_m: [-8.0, 0.0, 12.0]}
  - {id: F2, start_m: [-16.0, 0.0, 12.0]}
leader: L
target_m: [70.0, 0.0, 12.0]
formation:
  slots:
    - {vehicle: F1, offset_m: [-8.0, 0.0, 0.0]}
    - {vehicle: F2, offset_m: [-16.0, 0.0, 0.0]}
gains: {p_o_m: 8.0}
limits: {v_max_m_s: 4.0, a_max_m_s2: 3.0}
"""


async def test_a_killed_follower_is_flown_round_by_the_one_behind(
    tmp_path: Path, mosquitto: Mosquitto
) -> None:
    """F1, between the leader and F2 on one line, is killed in flight: its vehicle stops
    (PX4's offboard loss: Hold, then RTL home). F2's slot lies beyond it, so F2 must pass it:
    it does, never closer than 2 m to where F1's vehicle really is at the same moment (both
    autopilots' own GLOBAL_POSITION_INT on the GCS port: the emulator sends every vehicle's
    position of one step together, F1's before F2's, so each F2 position is paired with the F1
    position just before it; not anything the companions say). F1's home lies on F2's path: comparing F2's whole path with where
    F1 finally rests failed whenever F1's return home ended before the run did."""
    import pymap3d

    mission = tmp_path / "line.yaml"
    mission.write_text(LINE)
    out = tmp_path / "run"
    gcs = free_udp_port_range(1)
    codec = MavCodec(255, 190)
    f1_pos: list[tuple[float, float, float]] = []
    gaps: list[float] = []  # |F2 - F1| at each F2 position

    class Gcs(asyncio.DatagramProtocol):
        def datagram_received(self, data: bytes, addr: Any) -> None:
            for m in codec.decode(data):
                if m.get_type() == "GLOBAL_POSITION_INT" and m.get_srcSystem() in (2, 3):
                    e, n, u = pymap3d.geodetic2enu(
                        m.lat / 1e7, m.lon / 1e7, m.alt / 1e3, 47.397742, 8.545594, 488.0
                    )
                    here = (float(e), float(n), float(u))
                    if m.get_srcSystem() == 2:
                        f1_pos.append(here)
                    elif f1_pos:
                        gaps.append(math.dist(here, f1_pos[-1]))

    loop = asyncio.get_running_loop()
    tr, _ = await loop.create_datagram_endpoint(Gcs, local_addr=("127.0.0.1", gcs))
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "companion", "run", str(mission), "--speedup", SPEEDUP,
        "--out", str(out), "--no-plots", "--broker", mosquitto.url, "--gcs-port", str(gcs),
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT, cwd=ROOT,
    )  # fmt: skip
    _STARTED.append(proc)
    watch = Watch(mosquitto.url)
    watch.topics = Topics("line")
    try:
        async with asyncio.TaskGroup() as tg:
            w = tg.create_task(watch.run())
            await wait_until(lambda: watch.phase("F2") == "go", GO_WAIT_S, "F2 in go")
            await wait_until(lambda: bool(f1_pos) and f1_pos[-1][0] > 4.0, 60.0, "F1 under way")
            os.kill(companion_pid(proc.pid, "F1"), signal.SIGKILL)
            rc, text = await finish(proc)
            w.cancel()
    finally:
        tr.close()
    assert rc == 1, "a killed companion makes the run fail"
    stopped_x = max(p[0] for p in f1_pos)  # where F1 braked to a stop (home is back west)
    samples = np.load(out / "vehicles" / "F2" / "samples.npz")
    q = samples["q_m"]
    assert q[-1, 0] > stopped_x + 5.0, f"F2 got past F1 (F2 at {q[-1]}, F1 stopped at {stopped_x})"
    assert len(gaps) > 50, "too few positions of F2 on the GCS port"
    closest = min(gaps)
    assert closest >= 2.0, f"F2 came within {closest:.2f} m of F1"
    ends = end_event(out, "F2")
    assert ends["outcome"] == "success", text


async def test_sigkill_keeps_the_log_to_the_last_second_and_takes_every_child_along(
    tmp_path: Path, mosquitto: Mosquitto
) -> None:
    """A companion killed with SIGKILL mid-flight leaves its samples on disk up to within 1 s
    of its last state on the bus; `iapf run` killed with SIGKILL takes its broker, emulator
    and companions with it (the kernel's parent-death signal, their own parent watch)."""
    out = tmp_path / "run"
    proc = await start_run(out, "--broker", mosquitto.url)
    watch = Watch(mosquitto.url)
    async with asyncio.TaskGroup() as tg:
        w = tg.create_task(watch.run())
        await wait_until(lambda: watch.phase("F2") == "go", GO_WAIT_S, "F2 in go")
        t_go = watch.state_t["F2"]
        await wait_until(lambda: watch.state_t["F2"] >= t_go + 3.0, 60.0, "F2 3 s into go")
        f2 = companion_pid(proc.pid, "F2")
        os.kill(f2, signal.SIGKILL)
        await wait_until(
            lambda: (s := watch.status.get("F2")) is not None and not s.online,
            30.0, "F2's last-will",
        )  # fmt: skip
        last_state_t = watch.state_t["F2"]
        kids = [pid for pid in children_of(proc.pid) if pid != f2]
        assert len(kids) == 3  # the emulator, L and F1 (the broker is the test's mosquitto)
        proc.kill()
        await proc.wait()
        await wait_until(
            lambda: not any(alive(pid) for pid in kids), 20.0, "the run's children gone"
        )
        w.cancel()
    samples = load_samples(out / "vehicles" / "F2")
    assert samples is not None
    assert not (out / "vehicles" / "F2" / "samples.npz").exists()  # it never exited cleanly
    assert float(samples["t_s"][-1]) >= last_state_t - 1.0
    assert np.all(np.diff(samples["t_s"]) > 0)  # the parts in order, none twice
