"""`iapf preflight`: the verdicts (pure), and against emulated PX4 / ArduCopter over real UDP."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import subprocess
import sys
from collections.abc import AsyncIterator
from pathlib import Path

import pytest
import yaml
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.fly.preflight import EKF_NEEDED, Probe, evaluate, firmware_version, passed
from companion.mavlink.types import GeoPoint
from companion.mission import load_mission
from tests.support import TIMEOUT_SCALE, free_tcp_port, free_udp_port_range

ROOT = Path(__file__).resolve().parents[2]
DEMO = ROOT / "missions" / "demo.yaml"
MISSION = load_mission(DEMO)
HOME_L = GeoPoint(MISSION.origin.lat_deg, MISSION.origin.lon_deg, MISSION.origin.alt_m)


def good(autopilot: str = "px4") -> Probe:
    return Probe(
        "L", "udpin://127.0.0.1:1", autopilot=autopilot, sysid=1, firmware="1.14.0",
        gps_fix=3, satellites=12, ekf_flags=EKF_NEEDED, ekf_variance=0.05, ahrs_ok=True,
        prearm_ok=True, origin_set=True, battery_pct=95.0, battery_v=16.4, home=HOME_L,
        limits={"v_xy_m_s": 12.0, "climb_m_s": 3.0, "descent_m_s": 1.5, "a_xy_m_s2": 5.0},
        clock_offset_s=0.01, rtt_s=0.004, frames=500, gaps=0,
    )  # fmt: skip


def failures(p: Probe, **kw: object) -> dict[str, str]:
    return {c.item: c.why for c in evaluate(p, MISSION, **kw) if c.level == "fail"}  # type: ignore[arg-type]


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_a_healthy_vehicle_at_its_start_passes(autopilot: str) -> None:
    checks = evaluate(good(autopilot), MISSION)
    assert passed(checks), checks
    assert {c.item for c in checks} >= {"autopilot", "gps", "ekf", "battery", "home", "limits",
                                        "fence", "signing", "clock", "link"}  # fmt: skip


def test_each_bad_reading_fails_its_row_with_the_reason() -> None:
    p = good()
    far = GeoPoint(HOME_L.lat_deg + 1000.0 / 111_195.0, HOME_L.lon_deg, HOME_L.alt_m)
    why = failures(dataclasses.replace(p, home=far))["home"]
    assert why.startswith("home 99") and "m from start_m (tolerance 3 m)" in why
    assert "3-D fix" in failures(dataclasses.replace(p, gps_fix=2))["gps"]
    assert "6 satellites" in failures(dataclasses.replace(p, satellites=5))["gps"]
    assert "below 50 %" in failures(dataclasses.replace(p, battery_pct=30.0))["battery"]
    assert "2 s off" in failures(dataclasses.replace(p, clock_offset_s=-3.5))["clock"]
    assert "lost" in failures(dataclasses.replace(p, frames=90, gaps=10))["link"]
    assert "already armed" in failures(dataclasses.replace(p, armed=True))["armed"]
    assert "px4" in failures(p, expected_autopilot="ardupilot")["autopilot"]
    assert "pre-arm" in failures(dataclasses.replace(p, prearm_ok=False))["ekf"]
    unsigned = dataclasses.replace(p, signing_key=True, signed_rx=0)
    assert "unsigned" in failures(unsigned)["signing"]
    assert passed(evaluate(dataclasses.replace(unsigned, signed_rx=500), MISSION))
    assert failures(Probe("L", "udpin://x", error="no HEARTBEAT"))["link"] == "no HEARTBEAT"


def test_ardupilot_ekf_needs_every_estimate_and_small_variances() -> None:
    p = good("ardupilot")
    no_abs = EKF_NEEDED & ~mavlink.EKF_POS_HORIZ_ABS
    assert "POS_HORIZ_ABS" in failures(dataclasses.replace(p, ekf_flags=no_abs))["ekf"]
    assert "variance" in failures(dataclasses.replace(p, ekf_variance=0.9))["ekf"]


def test_low_autopilot_limits_and_an_off_fence_warn_but_pass() -> None:
    p = dataclasses.replace(
        good("ardupilot"),
        limits={"v_xy_m_s": 2.0, "climb_m_s": 3.0, "descent_m_s": 1.5, "a_xy_m_s2": 5.0},
        fence={"FENCE_ENABLE": 0.0, "FENCE_ACTION": 1.0},
    )
    checks = {c.item: c for c in evaluate(p, MISSION)}
    assert checks["limits"].level == "warn" and "WPNAV_SPEED 2 < 5" in checks["limits"].value
    assert checks["fence"].level == "warn"  # the demo mission has a geofence
    assert passed(list(checks.values()))


def test_the_fence_items_the_autopilot_holds_are_named_and_others_warn() -> None:
    from companion.mavlink.fence import box_corners_deg, polygon_items

    fence = MISSION.limits.geofence
    assert fence is not None
    on = {"FENCE_ENABLE": 1.0, "FENCE_ACTION": 1.0}
    base = dataclasses.replace(good("ardupilot"), fence=on)

    def row(items: object) -> object:
        checks = {
            c.item: c for c in evaluate(dataclasses.replace(base, fence_items=items), MISSION)
        }  # type: ignore[arg-type]
        return checks["fence"]

    none = row([])
    assert none.level == "ok" and "no fence items" in none.value
    ours = row(polygon_items(box_corners_deg(fence, MISSION.origin)))
    assert ours.level == "ok" and "the mission's polygon" in ours.value
    small = fence.model_copy(update={"max_m": (5.0, 5.0, 10.0)})
    theirs = row(polygon_items(box_corners_deg(small, MISSION.origin)))
    assert theirs.level == "warn" and "4 fence items of its own" in theirs.value
    assert "kept" in theirs.why
    unread = row(None)
    assert unread.level == "ok" and "fence items not readable" in unread.value


def test_firmware_versions_decode_as_the_autopilots_print_them() -> None:
    assert firmware_version((4 << 24) | (5 << 16) | (7 << 8) | 0xFF) == "4.5.7"
    assert firmware_version((1 << 24) | (15 << 16) | (0 << 8) | 0) == "1.15.0-dev"


# -- against the emulator ------------------------------------------------------------------


async def start_emulator(mission: Path, autopilot: str, base: int) -> asyncio.subprocess.Process:
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "sim_bridge", "--mission", str(mission), "--autopilot", autopilot,
        "--base-port", str(base), "--fidelity", "ideal", "--boot-s", "1", "--log-level", "error",
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.DEVNULL, cwd=ROOT,
    )  # fmt: skip
    assert proc.stdout is not None
    async with asyncio.timeout(30.0 * TIMEOUT_SCALE):  # a safety net on a busy machine
        while (line := await proc.stdout.readline()) and line.strip() != b"READY":
            pass
    assert line.strip() == b"READY", f"the emulator exited before READY ({proc.returncode})"
    return proc


@pytest.fixture(params=["px4", "ardupilot"])
async def fleet_at(request: pytest.FixtureRequest, tmp_path: Path) -> AsyncIterator[
    tuple[str, Path, Path]
]:  # fmt: skip
    """An emulated demo fleet booted with F1 1 km north of its start_m: (autopilot, fleet
    file, the demo itself re-written with F1 where the emulator booted it)."""
    doc = yaml.safe_load(DEMO.read_text())
    doc["vehicles"][1]["start_m"][1] += 1000.0
    del doc["limits"]["geofence"]  # the demo's would not hold F1 where it booted
    booted = tmp_path / "booted.yaml"
    booted.write_text(yaml.safe_dump(doc))
    base = free_udp_port_range(3)
    proc = await start_emulator(booted, request.param, base)
    fleet = tmp_path / "fleet.yaml"
    fleet.write_text(
        "fleet_version: 1\nvehicles:\n"
        + "".join(f"  {vid}: {{connect: 'udpin://127.0.0.1:{base + i}', autopilot: "
                  f"{request.param}}}\n" for i, vid in enumerate(("L", "F1", "F2")))
    )  # fmt: skip
    try:
        yield request.param, fleet, booted
    finally:
        if proc.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                proc.terminate()
        try:
            # communicate, not wait: it reads the rest of stdout and closes the pipe, which
            # left to the garbage collector is an unclosed-transport warning (an error here)
            async with asyncio.timeout(10.0 * TIMEOUT_SCALE):
                await proc.communicate()
        except TimeoutError:
            proc.kill()
            await proc.communicate()


async def iapf(*args: str, timeout_s: float = 90.0) -> tuple[int, str, str]:
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "companion", *args,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE, cwd=ROOT,
    )  # fmt: skip
    async with asyncio.timeout(timeout_s):
        out, err = await proc.communicate()
    assert proc.returncode is not None
    return proc.returncode, out.decode(), err.decode()


@pytest.mark.timeout(150)
async def test_preflight_passes_at_the_start_and_fails_a_vehicle_booted_1_km_away(
    fleet_at: tuple[str, Path, Path],
) -> None:
    autopilot, fleet, booted = fleet_at
    # against the mission the vehicles were booted for: every row passes
    rc, out, err = await iapf("preflight", str(booted), "--fleet", str(fleet))
    assert rc == 0, out + err
    assert "3 of 3 vehicles pass" in out and "FAIL" not in out
    version = "1.14.0" if autopilot == "px4" else "4.5.7"
    assert out.count(version) == 3, out  # AUTOPILOT_VERSION of each
    # against the demo: F1's home is 1 km from its start_m, the others pass
    rc, out, err = await iapf("preflight", str(DEMO), "--fleet", str(fleet))
    assert rc == 1, out + err
    fails = [line for line in out.splitlines() if line.startswith("FAIL ")]
    assert len(fails) == 1 and fails[0].startswith("FAIL F1 home: home 1000.0 m from start_m")
    assert "2 of 3 vehicles pass" in out
    # one vehicle alone
    rc, out, err = await iapf(
        "preflight", str(DEMO), "--connect", fleet_url(fleet, "L"), "--vehicle", "L"
    )
    assert rc == 0 and "1 of 1 vehicles pass" in out, out + err


def fleet_url(fleet: Path, vid: str) -> str:
    return str(yaml.safe_load(fleet.read_text())["vehicles"][vid]["connect"])


@pytest.mark.timeout(150)
@pytest.mark.parametrize("fleet_at", ["px4"], indirect=True)  # the refusal is iapf fly's
async def test_iapf_fly_refuses_to_start_when_preflight_fails(
    fleet_at: tuple[str, Path, Path], tmp_path: Path
) -> None:
    _, fleet, _ = fleet_at
    out_dir = tmp_path / "run"
    rc, out, err = await iapf("fly", str(DEMO), "--fleet", str(fleet), "--out", str(out_dir))
    assert rc == 1, out + err
    assert "FAIL F1 home" in out and "preflight failed" in err
    assert not (out_dir / "vehicles").exists(), "no companion started"


def test_preflight_bad_input_is_one_line_and_exit_2(tmp_path: Path) -> None:
    def run(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "companion", "preflight", *args],
                              capture_output=True, text=True, cwd=ROOT, timeout=60)  # fmt: skip

    r = run(str(DEMO), "--connect", "udpin://127.0.0.1:1")
    assert r.returncode == 2 and r.stderr.strip() == "iapf preflight: --connect needs --vehicle ID"
    r = run(str(DEMO), "--connect", "udpin://127.0.0.1:1", "--vehicle", "X")
    assert r.returncode == 2 and "not in mission demo" in r.stderr
    r = run(str(DEMO), "--connect", "bogus://x", "--vehicle", "L")
    assert r.returncode == 2 and "Traceback" not in r.stderr and "vehicle L" in r.stderr


def test_a_vehicle_that_never_answers_fails_within_the_bound(tmp_path: Path) -> None:
    port = free_udp_port_range(1)
    r = subprocess.run(
        [sys.executable, "-m", "companion", "preflight", str(DEMO), "--connect",
         f"udpin://127.0.0.1:{port}", "--vehicle", "F2", "--connect-timeout", "1"],
        capture_output=True, text=True, cwd=ROOT, timeout=60,
    )  # fmt: skip
    assert r.returncode == 1, r.stdout + r.stderr
    assert f"FAIL F2 link: no autopilot HEARTBEAT on udpin://127.0.0.1:{port}" in r.stdout


@pytest.mark.parametrize("how", ["tcp refused", "no serial device"])
def test_a_link_that_cannot_be_opened_fails_its_vehicle_in_one_line(
    tmp_path: Path, how: str
) -> None:
    """A TCP autopilot that refuses the connection, a serial device that is not there: that
    vehicle's row fails with the reason (exit 1), no traceback."""
    if how == "tcp refused":
        connect, url = f"tcp:127.0.0.1:{free_tcp_port()}", "tcpout://127.0.0.1:"
    else:
        connect, url = f"{tmp_path / 'ttyNONE'},57600", f"serial://{tmp_path / 'ttyNONE'}:57600"
    r = subprocess.run(
        [sys.executable, "-m", "companion", "preflight", str(DEMO), "--connect", connect,
         "--vehicle", "L", "--connect-timeout", "1"],
        capture_output=True, text=True, cwd=ROOT, timeout=60,
    )  # fmt: skip
    assert r.returncode == 1 and "Traceback" not in r.stdout + r.stderr, r.stdout + r.stderr
    fail = [x for x in r.stdout.splitlines() if x.startswith("FAIL L link: ")]
    assert len(fail) == 1 and url in fail[0], r.stdout
