"""A killed follower on real firmware is flown round by the others.

Three vehicles in file; in flight (phase go) the middle one's companion is killed with SIGKILL.
Its autopilot then does what it does when its offboard source dies (ArduCopter GUIDED: the last
velocity target for GUID_TIMEOUT, then it stops and hovers; PX4: the offboard-loss failsafe
after COM_OF_LOSS_T). Its positions are then in no companion's log, so the test records them
itself from the autopilot, over a MAVLink connection of its own (ArduCopter: SERIAL2, TCP
5763+10i, which nobody else uses; PX4: its GCS link, UDP 18570+i, which answers where our
datagrams come from), and checks the distance from every other vehicle (their companion logs,
on the same vehicle clock: SYSTEM_TIME, which every instance starts at one UNIX second).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import statistics
import sys
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pymap3d
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.fly import sitl
from companion.fly.merge import read_events
from tests.companion.test_flight import companion_pid
from tests.sitl.conftest import ROOT, processes_under, simulator_failure
from tests.support import wait_until

pytestmark = pytest.mark.sitl

ORIGIN = (47.397742, 8.545594, 488.0)
# L ahead, F1 8 m behind it, F2 8 m behind F1, all on one line to the target. F2's slot
# (x = 29) lies about 17 m beyond where a killed ArduCopter F1 comes to a stop (x = 12), so F2
# has to pass it.
LINE = """\
schema_version: 1
name: sitl_line
description: Three vehicles in file; the middle one is killed and must be flown round.
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
vehicles:
  - {id: L,  start_m: [0.0, 0.0, 10.0]}
  - {id: F1, start_m: [-8.0, 0.0, 10.0]}
  - {id: F2, start_m: [-16.0, 0.0, 10.0]}
leader: L
target_m: [45.0, 0.0, 10.0]
formation:
  slots:
    - {vehicle: F1, offset_m: [-8.0, 0.0, 0.0]}
    - {vehicle: F2, offset_m: [-16.0, 0.0, 0.0]}
gains: {p_o_m: 8.0}
limits:
  v_max_m_s: 3.0
  a_max_m_s2: 2.0
  climb_m_s: 2.0
  descent_m_s: 1.5
  min_separation_m: 2.0
  vehicle_radius_m: 0.5
  geofence: {min_m: [-30.0, -30.0, 2.0], max_m: [70.0, 30.0, 30.0]}
sim: {t_max_s: 120.0}
"""
MIN_SEPARATION_M = 2.0  # = limits.min_separation_m above
KILLED = "F1"
KILLED_INDEX = 1  # its place in the mission: instance base + 1
KILL_AT_X_M = -3.0  # killed once it is 5 m under way (cruising)
ARDUCOPTER_SERIAL2_OFFSET = 3  # 5763 + 10 i: neither the companion (5760) nor the probe (5762)
PX4_GCS_LOCAL_BASE = 18570  # PX4 instance i's GCS link listens on 18570 + i (px4-rc.mavlink)


@dataclass
class Track:
    """What one autopilot says on our own link: positions in the mission frame on its boot
    clock, the offset from that clock to its SYSTEM_TIME (UNIX), modes and STATUSTEXT."""

    sysid: int
    pos: list[tuple[float, float, float, float]] = field(default_factory=list)  # t_boot, x, y, z
    offsets: list[float] = field(default_factory=list)  # SYSTEM_TIME unix - boot [s]
    modes: list[tuple[float, str]] = field(default_factory=list)  # t_boot, mode when it changed
    texts: list[tuple[float, str]] = field(default_factory=list)  # t_boot, STATUSTEXT

    @property
    def t_boot(self) -> float:
        return self.pos[-1][0] if self.pos else 0.0

    def on_message(self, m: mavlink.MAVLink_message) -> None:
        if m.get_srcSystem() != self.sysid or m.get_srcComponent() != 1:
            return
        kind = m.get_type()
        if kind == "GLOBAL_POSITION_INT":
            e, n, u = pymap3d.geodetic2enu(m.lat / 1e7, m.lon / 1e7, m.alt / 1e3, *ORIGIN)
            self.pos.append((m.time_boot_ms / 1e3, float(e), float(n), float(u)))
        elif kind == "SYSTEM_TIME" and m.time_unix_usec > 0:
            self.offsets.append(m.time_unix_usec / 1e6 - m.time_boot_ms / 1e3)
        elif kind == "HEARTBEAT":
            mode = mavutil.mode_string_v10(m)
            if not self.modes or self.modes[-1][1] != mode:
                self.modes.append((self.t_boot, mode))
        elif kind == "STATUSTEXT":
            self.texts.append((self.t_boot, str(m.text)))

    def unix(self) -> tuple[np.ndarray, np.ndarray]:
        """(t [UNIX s, the vehicle clock the companions log], positions [n, 3])."""
        assert self.offsets, "the autopilot sent no SYSTEM_TIME with UNIX time"
        a = np.asarray(self.pos)
        return a[:, 0] + statistics.median(self.offsets), a[:, 1:]


Send = Callable[[bytes], None]
Receive = Callable[[], Awaitable[bytes]]  # b"" when the autopilot is gone


@contextlib.asynccontextmanager
async def tcp_client(port: int) -> AsyncIterator[tuple[Send, Receive]]:
    """ArduCopter's TCP serial port, connected as soon as it listens."""
    while True:
        try:
            reader, writer = await asyncio.open_connection("127.0.0.1", port)
            break
        except OSError:
            await asyncio.sleep(0.5)
    try:
        yield writer.write, lambda: reader.read(65536)
    finally:
        writer.close()
        with contextlib.suppress(OSError):
            await writer.wait_closed()


class _Datagrams(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.queue: asyncio.Queue[bytes] = asyncio.Queue()

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.queue.put_nowait(data)


@contextlib.asynccontextmanager
async def udp_client(port: int) -> AsyncIterator[tuple[Send, Receive]]:
    """A PX4 MAVLink UDP port: PX4 answers where our datagrams come from (any free port)."""
    loop = asyncio.get_running_loop()
    transport, proto = await loop.create_datagram_endpoint(_Datagrams, local_addr=("127.0.0.1", 0))
    try:
        yield lambda data: transport.sendto(data, ("127.0.0.1", port)), proto.queue.get
    finally:
        transport.close()


async def record(
    track: Track, client: contextlib.AbstractAsyncContextManager[tuple[Send, Receive]]
) -> None:
    """Ask for GLOBAL_POSITION_INT at 10 Hz and SYSTEM_TIME at 1 Hz (SET_MESSAGE_INTERVAL,
    with a GCS HEARTBEAT) and record what comes until cancelled or the autopilot is gone."""
    mav = mavlink.MAVLink(None, srcSystem=250, srcComponent=190)
    mav.robust_parsing = True
    async with client as (send, receive):
        next_ask = 0.0
        while True:
            now = time.monotonic()
            if now >= next_ask:  # again every 5 s: asked during boot, an interval can be lost
                next_ask = now + 5.0
                hb = mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                          0, 0, 0)  # fmt: skip
                send(hb.pack(mav))
                for msg_id, interval_us in ((33, 100_000), (2, 1_000_000)):
                    cmd = mav.command_long_encode(
                        track.sysid, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                        msg_id, interval_us, 0, 0, 0, 0, 0,
                    )  # fmt: skip
                    send(cmd.pack(mav))
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(0.5):
                    chunk = await receive()
                    if not chunk:
                        return
                    for m in mav.parse_buffer(chunk) or []:
                        track.on_message(m)


def num(x: object) -> float:
    assert isinstance(x, int | float), x
    return float(x)


def swarm_times(out: Path, vid: str, phase: str) -> list[float]:
    """When ``vid`` entered ``phase``, on its swarm clock (the samples' t_s)."""
    events = read_events(out / "vehicles" / vid)
    return [num(e["swarm_t_s"]) for e in events if e.get("phase") == phase]


def lost_at(out: Path, vid: str) -> float:
    """When ``vid`` counted the killed vehicle lost, on its swarm clock. Events carry the
    vehicle's boot time; its go event carries both, which places the rest on the swarm clock."""
    events = read_events(out / "vehicles" / vid)
    go = next(e for e in events if e.get("phase") == "go")
    lost = [e for e in events if e["event"] == "vehicle_lost" and e.get("vehicle") == KILLED]
    assert lost, f"{vid} never counted {KILLED} lost"
    return num(go["swarm_t_s"]) + num(lost[0]["t_s"]) - num(go["t_s"])


def phases(folder: Path) -> list[str]:
    if not (folder / "events.jsonl").is_file():
        return []
    return [str(e["phase"]) for e in read_events(folder) if e["event"] == "phase"]


@dataclass
class Closest:
    vehicle: str
    distance_m: float
    after_kill_s: float  # when, from the kill [s]
    covered: float  # share of this vehicle's go samples the killed vehicle's track covers


def closest_approach(out: Path, vid: str, t1: np.ndarray, q1: np.ndarray, t_kill: float) -> Closest:
    """Minimum distance from ``vid`` (its samples.npz, from its go phase on) to the killed
    vehicle's recorded track, interpolated at ``vid``'s sample times."""
    s = np.load(out / "vehicles" / vid / "samples.npz")
    t, q = s["t_s"], s["q_m"]
    go = swarm_times(out, vid, "go")
    assert go, f"{vid} never reached go"
    k = t >= go[0]
    t, q = t[k], q[k]
    inside = (t >= t1[0]) & (t <= t1[-1])
    other = np.stack([np.interp(t[inside], t1, q1[:, j]) for j in range(3)], axis=1)
    d = np.linalg.norm(q[inside] - other, axis=1)
    i = int(np.argmin(d))
    return Closest(vid, float(d[i]), float(t[inside][i] - t_kill), float(inside.mean()))


def describe(track: Track, boot_at_kill: float) -> str:
    modes = ", ".join(f"{m} at {t - boot_at_kill:+.1f} s" for t, m in track.modes)
    texts = "; ".join(f"{t - boot_at_kill:+.1f} s {x}" for t, x in track.texts[-12:])
    return f"modes: {modes}\nSTATUSTEXT: {texts}"


async def kill_the_middle_one(
    fw: sitl.Firmware,
    tmp_path: Path,
    base: int,
    client: contextlib.AbstractAsyncContextManager[tuple[Send, Receive]],
    *,
    stops_in_place: bool,
) -> None:
    """Fly LINE on ``fw`` (instances ``base``..), kill F1's companion once it cruises, record
    F1 over ``client``, and check everyone's distance to it. ``stops_in_place``: the autopilot
    hovers where its last setpoint ran out (ArduCopter), so F2 must have flown past it."""
    mission = tmp_path / "line.yaml"
    mission.write_text(LINE)
    out = tmp_path / "run"
    track = Track(sysid=base + KILLED_INDEX + 1)
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "companion", "run", str(mission), "--sim", fw.kind,
        "--sitl-instance-base", str(base), "--out", str(out), "--no-plots", "--timeout", "170",
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT, cwd=ROOT,
    )  # fmt: skip
    output = asyncio.create_task(proc.communicate())
    recorder = asyncio.create_task(record(track, client))
    try:
        await wait_until(
            lambda: "go" in phases(out / "vehicles" / KILLED) or output.done(), 200.0, "F1 in go"
        )
        if output.done():  # the run ended before: say how, not a timeout
            text = output.result()[0].decode(errors="replace")
            raise AssertionError(f"the run ended before F1's go\n{text[-3000:]}")
        await wait_until(
            lambda: bool(track.pos) and track.pos[-1][1] > KILL_AT_X_M, 30.0, "F1 under way"
        )
        os.kill(companion_pid(proc.pid, KILLED), signal.SIGKILL)
        boot_at_kill = track.t_boot
        async with asyncio.timeout(200):
            stdout, _ = await output
    finally:
        if proc.returncode is None:
            proc.terminate()
            await proc.wait()
        recorder.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await recorder
    text = stdout.decode(errors="replace")
    assert processes_under(tmp_path) == [], "SITL processes left behind"
    assert proc.returncode == 1, f"a killed companion makes the run fail\n{text[-3000:]}"

    t1, q1 = track.unix()
    t_kill = boot_at_kill + statistics.median(track.offsets)
    after = t1 > t_kill + 8.0  # what its autopilot did on its own has begun
    rest = q1[after].mean(axis=0)
    drift = float(np.linalg.norm(q1[after] - rest, axis=1).max())
    top = float(q1[t1 > t_kill, 2].max())
    what = describe(track, boot_at_kill)
    closest = [closest_approach(out, vid, t1, q1, t_kill) for vid in ("L", "F2")]
    np.savez(tmp_path / "killed_track.npz", t_s=t1, q_m=q1, t_kill_s=t_kill)  # for a post-mortem
    f2 = np.load(out / "vehicles" / "F2" / "samples.npz")["q_m"]
    go, arrived = swarm_times(out, "L", "go"), swarm_times(out, "L", "arrived")
    lost = {vid: lost_at(out, vid) - t_kill for vid in ("L", "F2")}
    lines = [f"F1 killed {t_kill - go[0]:.1f} s after the leader's go, at x = "
             f"{q1[t1 <= t_kill][-1][0]:.1f} m; counted lost "
             + ", ".join(f"by {vid} {dt:+.1f} s after it" for vid, dt in lost.items()),
             f"leader: go to arrived {arrived[0] - go[0] if arrived else float('nan'):.1f} s",
             f"F1 from 8 s after the kill: mean {np.round(rest, 2).tolist()}, all within "
             f"{drift:.2f} m of it; highest after the kill {top:.1f} m; last "
             f"{np.round(q1[-1], 2).tolist()}",
             *(f"{c.vehicle}: closest {c.distance_m:.2f} m to F1, {c.after_kill_s:+.1f} s "
               f"from the kill ({c.covered:.0%} of its go samples covered)" for c in closest),
             f"F2 ended at {np.round(f2[-1], 2).tolist()}", what]  # fmt: skip
    summary_path = out / "summary.json"
    s: dict[str, Any] = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    lines.append(
        f"summary: reached {s.get('reached')}, time to goal {s.get('time_to_goal_s')} s, "
        f"collisions {s.get('collisions')}, min separation {s.get('min_separation_m')} m"
    )
    report = "\n".join(lines)
    print(report)
    (tmp_path / "lost_vehicle.txt").write_text(report + "\n")

    assert any(m.startswith("GUIDED") or "OFFBOARD" in m for _, m in track.modes), report
    assert all(c.covered > 0.95 for c in closest), report  # F1's track spans the flight
    if stops_in_place:
        assert drift < 1.0, f"F1 did not hover\n{report}"
        assert f2[-1, 0] > rest[0] + 5.0, f"F2 did not get past F1\n{report}"
    for c in closest:
        assert c.distance_m >= MIN_SEPARATION_M, report
    assert s, f"no summary.json\n{text[-3000:]}"
    assert s["collisions"] == 0, f"{s['collision_events']}\n{report}"
    for vid in ("L", "F2"):
        ends = [e for e in read_events(out / "vehicles" / vid) if e["event"] == "end"]
        assert ends and ends[-1]["outcome"] == "success", f"{vid}: {ends}\n{report}"
    assert s["min_separation_m"] is not None, report
    assert s["min_separation_m"] >= MIN_SEPARATION_M, report


@pytest.mark.timeout(600)  # a second flight when the simulator failed
async def test_a_killed_arducopter_follower_is_flown_round_by_the_one_behind(
    arducopter: sitl.Firmware, tmp_path: Path
) -> None:
    """ArduCopter keeps F1's last velocity target, advanced by its last acceleration target,
    for GUID_TIMEOUT (3 s), then brakes and hovers in GUIDED. Measured (3 flights): killed at
    x = -2.8 m and 2.8 m/s, it sped up to 3.9 m/s and stopped 14.7-15.0 m further on, 5.5 s
    after the kill; the leader, held back by the formation, came within 3.05 / 2.81 / 2.41 m
    of it, F2 within 6.5-6.8 m while flying round it; since the others see the silent vehicle
    where it will be over the next 1.5 s too (fly/swarm_view.LOST_LOOKAHEAD_S), the leader
    6.69 / 6.86 m and F2 7.99 / 7.95 m (2 flights). Wall time about 100 s."""
    base = 6
    port = sitl.ARDUCOPTER_TCP_BASE + 10 * (base + KILLED_INDEX) + ARDUCOPTER_SERIAL2_OFFSET
    await twice_if_the_simulator_fails(
        lambda folder: kill_the_middle_one(
            arducopter, folder, base, tcp_client(port), stops_in_place=True
        ),
        tmp_path,
    )


@pytest.mark.timeout(600)  # a second flight when the simulator failed
async def test_a_killed_px4_follower_is_avoided_by_the_others(
    px4: sitl.Firmware, tmp_path: Path
) -> None:
    """PX4 brakes after COM_OF_LOSS_T (1 s; coast 4.3-5.9 m), then its offboard-loss action
    (RTL here) flies F1 back at 10 m to its home, 8 m behind its start, through where F2
    flies. Measured (4 flights): F2 came within 3.09 / 5.55 / 3.68 m of it, 4.9-6.8 s after
    the kill, while going round where F1 had stopped, once 1.88 m as F1 flew back at it; seeing
    it where it will be over the next 1.5 s as well: 7.35-7.55 m (5 flights). Wall time
    60-80 s."""
    base = 6
    port = PX4_GCS_LOCAL_BASE + base + KILLED_INDEX
    await twice_if_the_simulator_fails(
        lambda folder: kill_the_middle_one(
            px4, folder, base, udp_client(port), stops_in_place=False
        ),
        tmp_path,
    )


async def twice_if_the_simulator_fails(
    fly: Callable[[Path], Awaitable[None]], tmp_path: Path
) -> None:
    """``fly`` in tmp_path/first; once more in tmp_path/again if the firmware's own simulator
    failed there (conftest.simulator_failure): that flight says nothing about the companions."""
    first = tmp_path / "first"
    first.mkdir()
    try:
        await fly(first)
    except AssertionError:
        why = simulator_failure(first / "run")
        if why is None:
            raise
        print(f"the firmware's simulator failed ({why}); flying once more")
        again = tmp_path / "again"
        again.mkdir()
        await fly(again)
