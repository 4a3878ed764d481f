"""Fault options on the wire: latency and loss in simulated time, GPS noise, wind held off."""

from __future__ import annotations

import math
import re
import statistics

import pymap3d

from tests.sim_bridge.mavclient import (
    armed,
    command,
    connect,
    emulator,
    mavutil,
    recv,
    wait_armable,
    wait_mode,
)

M = mavutil.mavlink
LOITER = (4 << 16) | (3 << 24)


def _round_trip_s(c: object) -> float:
    """Simulated time between the newest LOCAL_POSITION_NED we hold and the reply to a request."""
    newest = recv(c, "LOCAL_POSITION_NED", 1)
    while True:  # drain to the newest one
        msg = c.recv_match(type="LOCAL_POSITION_NED", blocking=False)  # type: ignore[attr-defined]
        if msg is None:
            break
        newest = msg
    ack = command(c, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, timeout=1)
    assert ack.result == 0
    reply = recv(c, "LOCAL_POSITION_NED", 1, lambda m: m.time_boot_ms > newest.time_boot_ms)
    return (reply.time_boot_ms - newest.time_boot_ms) / 1000.0


def test_latency_is_simulated_time_and_loss_drops_datagrams() -> None:
    with emulator(
        "--speedup", "4", "--boot-s", "1", "--latency-ms", "150", "--loss", "0.2", "--seed", "5"
    ) as emu:
        c = connect(emu)
        wait_armable(c)
        # Out and back: at least two one-way latencies of simulated time.
        rtts = []
        while len(rtts) < 3:
            try:
                rtts.append(_round_trip_s(c))
            except AssertionError:
                continue  # the request or its reply was lost (20 % each way)
        assert min(rtts) >= 0.27
        # About 20 % of LOCAL_POSITION_NED go missing (30 Hz sim over ~3 s).
        first = recv(c, "LOCAL_POSITION_NED", 3)
        n, last = 0, first
        while last.time_boot_ms - first.time_boot_ms < 3000:
            last = recv(c, "LOCAL_POSITION_NED", 3)
            n += 1
        expected = (last.time_boot_ms - first.time_boot_ms) / 1000.0 * 30.0
        assert 0.4 * expected <= n <= 0.92 * expected  # (a busy machine may drop more)
    # The emulator's own count: about 20 % of what it meant to send was dropped.
    sent = sum(int(x) for x in re.findall(r"tx_datagrams=(\d+)", emu.stderr))
    m = re.search(r"dropped (\d+) inbound, (\d+) outbound", emu.stderr)
    assert m is not None
    dropped = int(m.group(2))
    assert 0.17 <= dropped / (sent + dropped) <= 0.23


def test_jitter_delays_but_never_reorders() -> None:
    # a datagram never overtakes an earlier one (MAVLink 2 signing refuses an overtaken frame)
    with emulator(
        "--speedup", "4", "--boot-s", "1", "--latency-ms", "100", "--jitter-ms", "50"
    ) as emu:
        c = connect(emu)
        seqs = []
        while len(seqs) < 300:
            msg = recv(c, "LOCAL_POSITION_NED", 3)
            seqs.append(msg.get_seq())
            while (m := c.recv_match(blocking=False)) is not None:  # type: ignore[attr-defined]
                if m.get_srcSystem() == 1:
                    seqs.append(m.get_seq())
    steps = [(b - a) % 256 for a, b in zip(seqs, seqs[1:], strict=False)]
    assert steps and all(0 < d < 128 for d in steps), f"reordered: {sorted(set(steps))[-5:]}"


def test_gps_noise_on_raw_gps_only_and_wind_is_held() -> None:
    args = (
        "--speedup",
        "5",
        "--boot-s",
        "1",
        "--gps-noise-m",
        "1.0",
        "--wind",
        "6,270",
        "--seed",
        "3",
    )
    with emulator(*args) as emu:
        c = connect(emu)
        wait_armable(c)
        raw, fused = [], []
        while len(raw) < 15:
            msg = recv(c, ["GPS_RAW_INT", "GLOBAL_POSITION_INT"], 3)
            if msg.get_type() == "GPS_RAW_INT":
                raw.append(
                    pymap3d.geodetic2enu(
                        msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1e3, 47.397742, 8.545594, 488.0
                    )
                )
            else:
                fused.append(
                    pymap3d.geodetic2enu(
                        msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1e3, 47.397742, 8.545594, 488.0
                    )
                )
        assert 0.4 < statistics.pstdev(p[0] for p in raw) < 2.0
        assert statistics.pstdev(p[0] for p in fused) < 0.01
        # Wind from the west (blowing east at 6 m/s): the hovering vehicle is pushed, then holds.
        assert command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
        assert command(c, M.MAV_CMD_NAV_TAKEOFF).result == 0
        wait_mode(c, LOITER, 20)
        start = recv(c, "LOCAL_POSITION_NED", 3)
        drift = 0.0
        while True:
            lp = recv(c, "LOCAL_POSITION_NED", 3)
            drift = max(drift, math.hypot(lp.x - start.x, lp.y - start.y))
            if lp.time_boot_ms - start.time_boot_ms > 15000:
                break
        assert drift < 2.0
        assert math.hypot(lp.x - start.x, lp.y - start.y) < 0.3
        att = recv(c, "ATTITUDE", 3)
        assert att.roll < -0.02  # leaning west, into the wind
        assert armed(recv(c, "HEARTBEAT", 3))


def test_the_position_drift_is_smooth_and_as_large_as_asked() -> None:
    """--pos-drift-m is an estimate's error: 2 m (1 sigma) over minutes, but never a jump
    (an Ornstein-Uhlenbeck position jumps 7 cm per 50 Hz step: a 3.6 m/s jitter), and the
    reported velocity carries its rate, so position and velocity agree."""
    import numpy as np

    from sim_bridge.faults import FaultConfig, Faults

    f = Faults(FaultConfig(pos_drift_m=2.0), 8, np.random.default_rng(3))
    dt, samples, steps = 0.02, [], []
    for k in range(30_000):  # 10 simulated minutes
        before = f.pos_error.copy()
        f.advance(dt)
        steps.append(float(np.abs(f.pos_error - before).max()))
        if k > 7_500 and k % 50 == 0:
            samples.append(f.pos_error.copy())
        if k == 20_000:
            rate = (f.pos_error - before) / dt
            assert np.allclose(rate, f.vel_error - before / Faults.DRIFT_TAU_S, atol=1e-9)
    sigma = float(np.std(np.array(samples)))
    assert 1.5 <= sigma <= 2.5, sigma
    assert max(steps) < 0.02, "at most 1 m/s of drift in any step"
