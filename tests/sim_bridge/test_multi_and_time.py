"""Several vehicles in one process (own sysid, port, EKF origin), and one simulated clock."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pymap3d
import pytest

from tests.sim_bridge.mavclient import (
    answer_step,
    armed,
    command,
    connect,
    emulator,
    mavutil,
    px4_mode,
    recv,
    setpoint_local,
    wait_armable,
    wait_mode,
)

M = mavutil.mavlink
ORIGIN = (47.397742, 8.545594, 488.0)
STARTS = [(0.0, 0.0), (-8.66, -5.0), (-8.66, 5.0)]
LOITER = (4 << 16) | (3 << 24)


def _mission(tmp_path: Path) -> Path:
    path = tmp_path / "three.yaml"
    lines = [
        "schema_version: 1",
        "name: three",
        f"origin: {{lat_deg: {ORIGIN[0]}, lon_deg: {ORIGIN[1]}, alt_m: {ORIGIN[2]}}}",
        "vehicles:",
    ]
    for k, (x, y) in enumerate(STARTS):
        lines.append(f"  - {{id: {'LF'[min(k, 1)]}{k}, start_m: [{x}, {y}, 20]}}")
    lines += ["leader: L0", "target_m: [200, 0, 20]"]
    path.write_text("\n".join(lines) + "\n")
    return path


def _enu(lat: float, lon: float, alt: float) -> np.ndarray:
    return np.array(pymap3d.geodetic2enu(lat, lon, alt, *ORIGIN))


def test_three_vehicles_own_sysids_ports_and_ekf_origins(tmp_path: Path) -> None:
    with emulator(
        "--mission", str(_mission(tmp_path)), "--speedup", "5", "--boot-s", "1", vehicles=3
    ) as emu:
        assert len(emu.lines) == 3
        for i, line in enumerate(emu.lines):
            assert re.search(rf"sysid {i + 1} .*127\.0\.0\.1:{emu.base_port + i}\b", line), line
        conns = [connect(emu, i) for i in range(3)]
        origins = []
        for i, c in enumerate(conns):
            hb = recv(c, "HEARTBEAT", 3)
            assert hb.get_srcSystem() == i + 1
            wait_armable(c)
            o = recv(c, "GPS_GLOBAL_ORIGIN", 10)
            origins.append((o.latitude / 1e7, o.longitude / 1e7, o.altitude / 1000.0))
            home = recv(c, "HOME_POSITION", 10)
            # HOME_POSITION's local x/y/z is the home's geodetic point seen from the EKF origin.
            n, e, d = pymap3d.geodetic2ned(
                home.latitude / 1e7, home.longitude / 1e7, home.altitude / 1000.0, *origins[-1]
            )
            assert (n, e, d) == pytest.approx((home.x, home.y, home.z), abs=0.03)
            # The vehicle booted on the ground at its mission start (x, y, 0).
            gp = recv(c, "GLOBAL_POSITION_INT", 3)
            enu = _enu(gp.lat / 1e7, gp.lon / 1e7, gp.alt / 1000.0)
            assert enu == pytest.approx([*STARTS[i], 0.0], abs=0.03)
        # Every EKF origin differs from the others and from the mission origin.
        pts = [_enu(*o) for o in origins]
        for a in range(3):
            assert np.linalg.norm(pts[a]) > 1.0
            for b in range(a + 1, 3):
                assert np.linalg.norm(pts[a] - pts[b]) > 1.0

        # Fly vehicle 2 somewhere; its GLOBAL_POSITION_INT agrees with LOCAL_POSITION_NED + origin.
        c = conns[2]
        assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=3).result == 0
        assert command(c, M.MAV_CMD_NAV_TAKEOFF, target=3).result == 0
        recv(c, "GLOBAL_POSITION_INT", 10, lambda m: m.relative_alt > 2000)
        local: dict[int, object] = {}
        matched = 0
        while matched < 5:
            msg = recv(c, ["LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"], 3)
            if msg.get_type() == "LOCAL_POSITION_NED":
                local[msg.time_boot_ms] = msg
                continue
            lp = local.get(msg.time_boot_ms)
            if lp is None:
                continue
            n, e, d = pymap3d.geodetic2ned(
                msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1000.0, *origins[2]
            )
            assert (n, e, d) == pytest.approx((lp.x, lp.y, lp.z), abs=0.03)
            assert msg.vx / 100 == pytest.approx(lp.vx, abs=0.01)
            matched += 1
        # The other vehicles did not move.
        for i in (0, 1):
            hb = recv(conns[i], "HEARTBEAT", 3)
            assert not armed(hb)
            gp = recv(conns[i], "GLOBAL_POSITION_INT", 3)
            assert abs(gp.relative_alt) < 20


DURATION_S = 6.0


def _newest(c: object) -> object:
    """The newest LOCAL_POSITION_NED: a busy client must not act on a stale backlog."""
    lp = recv(c, "LOCAL_POSITION_NED", 3)
    while True:
        nxt = c.recv_match(type="LOCAL_POSITION_NED", blocking=False)  # type: ignore[attr-defined]
        if nxt is None:
            return lp
        lp = nxt


def _fly(speedup: float) -> tuple[float, float, float]:
    """A fixed flight on the vehicle's clock; returns where it ends (local NED)."""
    with emulator("--speedup", str(speedup), "--boot-s", "1") as emu:
        c = connect(emu)
        wait_armable(c)
        assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
        assert command(c, M.MAV_CMD_NAV_TAKEOFF).result == 0
        wait_mode(c, LOITER, 20)
        lp = recv(c, "LOCAL_POSITION_NED", 3)
        t0 = lp.time_boot_ms
        start = (lp.x, lp.y)
        offboard_at = None
        while True:
            lp = _newest(c)
            t = (lp.time_boot_ms - t0) / 1000.0
            if offboard_at is None:
                setpoint_local(c, lp.time_boot_ms, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
                answer_step(c, lp.time_boot_ms)
                if t >= 1.2 and px4_mode(c, 6) == 0:  # (a lagging client may need a retry)
                    offboard_at = _newest(c).time_boot_ms
                continue
            tau = (lp.time_boot_ms - offboard_at) / 1000.0
            # Smooth there-and-back profile: v = V sin(pi tau / T) for T s, then zero.
            if tau < DURATION_S:
                k = math.pi / DURATION_S
                s, co = math.sin(k * tau), math.cos(k * tau)
                # (gentle accelerations: the client's own timing jitter matters less)
                vel = (1.0 * s, 0.5 * s, -0.25 * s)
                acc = (1.0 * k * co, 0.5 * k * co, -0.25 * k * co)
            else:
                vel, acc = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
            setpoint_local(c, lp.time_boot_ms, vel, acc)
            answer_step(c, lp.time_boot_ms)  # lockstep: the speed-up is a ceiling
            if tau > DURATION_S and math.hypot(lp.vx, lp.vy, lp.vz) < 0.01:
                assert math.dist(start, (lp.x, lp.y)) > 3.5  # it did fly somewhere (~4.3 m)
                return lp.x, lp.y, lp.z


def test_speedup_1_and_10_end_in_the_same_place() -> None:
    slow = _fly(1.0)
    fast = _fly(10.0)
    # Identical in the emulator (see test_model); what is left is the client's own jitter.
    assert math.dist(slow, fast) < 0.2, f"speedup 1 ended at {slow}, speedup 10 at {fast}"


def test_gcs_port_gets_every_vehicle_and_can_command_them() -> None:
    from tests.support import free_udp_port_range

    gcs_port = free_udp_port_range(1)
    with emulator(
        "--gcs-port", str(gcs_port), "--speedup", "5", "--boot-s", "1", vehicles=2
    ) as emu:
        gcs = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{gcs_port}",
            source_system=255,
            source_component=190,
            dialect="ardupilotmega",
        )
        emu.conns.append(gcs)
        seen: dict[int, tuple[str, int]] = {}
        while len(seen) < 2:
            hb = recv(gcs, "HEARTBEAT", 5)
            seen[hb.get_srcSystem()] = gcs.last_address
        assert sorted(seen) == [1, 2]
        # Each vehicle answers the GCS from its own socket, like QGroundControl expects.
        for sysid, addr in seen.items():
            gcs.last_address = addr
            ack = command(gcs, M.MAV_CMD_GET_MESSAGE_INTERVAL, 32, target=sysid)
            assert ack.get_srcSystem() == sysid and ack.target_system == 255
