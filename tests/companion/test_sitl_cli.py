"""`iapf homes`, `iapf report` and `iapf run --sim` without firmware: homes, plans, lifecycle.

The SITL launcher is exercised here with stand-in "firmware" (small shell scripts), so process
handling (sessions, SIGTERM then SIGKILL, an instance dying at boot) is tested on every run;
tests/sitl flies the real binaries when IAPF_ARDUCOPTER_SITL / IAPF_PX4_SITL are set.
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pymap3d
import pytest

from companion.errors import PeerError, UsageError, WaitTimeout
from companion.fly import sitl
from companion.mission import load_mission
from tests.support import wait_until

ROOT = Path(__file__).resolve().parents[2]
DEMO = ROOT / "missions" / "demo.yaml"

FIXED_HEADING = """\
schema_version: 1
name: fixed
origin: {lat_deg: -35.363261, lon_deg: 149.165230, alt_m: 584.0}
vehicles:
  - {id: A, start_m: [0.0, 0.0, 10.0]}
  - {id: B, start_m: [-300.0, 250.0, 12.0]}
  - {id: C, start_m: [1500.0, -2000.0, 10.0]}
leader: A
target_m: [0.0, 100.0, 10.0]
formation:
  heading: fixed
  heading_deg: 135.0
  slots:
    - {vehicle: B, offset_m: [-6.0, 4.0, 0.0]}
    - {vehicle: C, offset_m: [-6.0, -4.0, 0.0]}
"""


def iapf(*args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "companion", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=timeout_s,
    )


def enu(lat: float, lon: float, alt: float, mission_path: Path) -> np.ndarray:
    o = load_mission(mission_path).origin
    return np.array(pymap3d.geodetic2enu(lat, lon, alt, o.lat_deg, o.lon_deg, o.alt_m))


# ----------------------------------------------------------------------------------- iapf homes


@pytest.mark.parametrize("mission_name", ["demo", "fixed"])
def test_homes_round_trip_to_the_start_points_on_the_ground(
    tmp_path: Path, mission_name: str
) -> None:
    path = DEMO
    if mission_name == "fixed":
        path = tmp_path / "fixed.yaml"
        path.write_text(FIXED_HEADING)
    mission = load_mission(path)
    starts = np.array([v.start_m for v in mission.vehicles])
    out = iapf("homes", str(path))
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert len(lines) == len(mission.vehicles)
    for line, start in zip(lines, starts, strict=True):
        lat, lon, alt, heading = (float(x) for x in line.split(","))
        back = enu(lat, lon, alt, path)
        assert np.allclose(back[:2], start[:2], atol=0.01), (line, back, start)
        assert abs(back[2]) < 0.01  # on the ground: z = 0 of the mission frame
        # compass heading (CW from north) of the formation heading (CCW from east)
        assert heading == pytest.approx(90.0 if mission_name == "demo" else 315.0)

    csv = iapf("homes", str(path), "--format", "csv")
    rows = csv.stdout.splitlines()
    assert rows[0] == "id,lat,lon,alt"
    assert [r.split(",")[0] for r in rows[1:]] == list(mission.vehicle_ids)
    px4 = iapf("homes", str(path), "--format", "px4").stdout.splitlines()
    assert px4 == [",".join(line.split(",")[:3]) for line in lines]
    assert px4 == [r.split(",", 1)[1] for r in rows[1:]]
    env = iapf("homes", str(path), "--format", "px4-env").stdout.splitlines()
    for line, args in zip(env, px4, strict=True):
        values = dict(kv.split("=") for kv in line.split())
        assert ",".join(values[k] for k in ("PX4_HOME_LAT", "PX4_HOME_LON", "PX4_HOME_ALT")) == args


def test_homes_of_a_bad_file_is_one_line_and_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(DEMO.read_text().replace("lat_deg: 47.397742", "lat_deg: 147.0"))
    out = iapf("homes", str(bad))
    assert out.returncode == 2
    assert out.stdout == ""
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{bad}: origin.lat_deg"), out.stderr
    missing = iapf("homes", str(tmp_path / "nope.yaml"))
    assert missing.returncode == 2 and len(missing.stderr.strip().splitlines()) == 1


# ------------------------------------------------------------------------------ firmware + plan


def fake_firmware(root: Path, kind: sitl.SimKind, script: str) -> Path:
    """A stand-in firmware folder laid out like the real one; the binary runs ``script``."""
    if kind == "arducopter":
        binary = root / "arducopter"
        root.mkdir(parents=True, exist_ok=True)
        (root / "copter.parm").write_text("FRAME_CLASS 1\n")
    else:
        binary = root / "bin" / "px4"
        (root / "etc" / "init.d-posix").mkdir(parents=True)
        binary.parent.mkdir(parents=True, exist_ok=True)
        (root / "bin" / "px4-param").write_text("px4")  # a flattened symlink, as in some copies
        (root / "bin" / "px4-alias.sh").write_text("# aliases\n")
    binary.write_text("#!/bin/sh\n" + script)
    binary.chmod(0o755)
    return root


def test_firmware_comes_from_the_option_or_the_variable_and_names_what_is_missing(
    tmp_path: Path,
) -> None:
    ac = fake_firmware(tmp_path / "ac", "arducopter", "exit 0\n")
    assert sitl.find_firmware("arducopter", ac, {}).binary == ac / "arducopter"
    fw = sitl.find_firmware("arducopter", None, {"IAPF_ARDUCOPTER_SITL": str(ac / "arducopter")})
    assert fw.data == ac / "copter.parm"
    with pytest.raises(UsageError, match="IAPF_ARDUCOPTER_SITL"):
        sitl.find_firmware("arducopter", None, {})
    (ac / "copter.parm").unlink()
    with pytest.raises(UsageError, match="copter.parm"):
        sitl.find_firmware("arducopter", ac, {})
    px4 = fake_firmware(tmp_path / "px4", "px4", "exit 0\n")
    assert sitl.find_firmware("px4", None, {"IAPF_PX4_SITL": str(px4)}).data == px4 / "etc"
    assert sitl.find_firmware("px4", px4 / "bin" / "px4", {}).binary == px4 / "bin" / "px4"
    with pytest.raises(UsageError, match="IAPF_PX4_SITL=.*bin/px4"):
        sitl.find_firmware("px4", None, {"IAPF_PX4_SITL": str(tmp_path)})


def test_plans_put_each_instance_at_its_home_with_its_own_ports_dir_and_sysid(
    tmp_path: Path,
) -> None:
    mission = load_mission(DEMO)
    homes = sitl.mission_homes(mission)
    ac = sitl.find_firmware("arducopter", fake_firmware(tmp_path / "ac", "arducopter", ""), {})
    specs = sitl.plan_instances(ac, mission, tmp_path / "sitl", instance_base=2, start_time_s=1234)
    assert [s.instance for s in specs] == [2, 3, 4]
    assert [s.connect_url for s in specs] == [f"tcpout://127.0.0.1:{p}" for p in (5780, 5790, 5800)]
    assert [s.probe for s in specs] == [("tcp", p) for p in (5782, 5792, 5802)]
    assert len({s.workdir for s in specs}) == 3
    for spec, home in zip(specs, homes, strict=True):
        argv = list(spec.argv)

        def arg(name: str, argv: list[str] = argv) -> str:
            return argv[argv.index(name) + 1]

        assert arg("--home") == home.ardupilot
        assert arg("--start-time") == "1234"  # one clock for the whole swarm
        assert arg("--sysid") == str(spec.instance + 1)
        assert arg("--instance") == str(spec.instance)
        assert arg("--speedup") == "1"
        assert arg("--defaults") == str(ac.data)
        assert arg("--serial0") == "tcp:0"
    px4 = sitl.find_firmware("px4", fake_firmware(tmp_path / "px4", "px4", ""), {})
    specs = sitl.plan_instances(px4, mission, tmp_path / "sitl", instance_base=7)
    assert [s.connect_url for s in specs] == [f"udpin://0.0.0.0:{p}" for p in (14547, 14548, 14549)]
    for spec, home in zip(specs, homes, strict=True):
        assert spec.argv[1:] == ("-i", str(spec.instance), "-d", str(px4.data))
        assert spec.env["PX4_SYS_AUTOSTART"] == "10040" and spec.env["PX4_SIMULATOR"] == "sihsim"
        got = tuple(float(spec.env[f"PX4_HOME_{k}"]) for k in ("LAT", "LON", "ALT"))
        assert got == pytest.approx((home.lat_deg, home.lon_deg, home.alt_m), abs=1e-3)
    with pytest.raises(UsageError, match="above 9"):
        sitl.plan_instances(px4, mission, tmp_path / "sitl", instance_base=8)


def test_px4_is_started_by_an_absolute_path_when_the_run_folder_is_relative(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """PX4 starts in its instance folder: a relative ``--out px4`` once gave it argv[0]
    'px4/sitl/px4-bin/px4', which is not found there."""
    px4 = sitl.find_firmware("px4", fake_firmware(tmp_path / "px4", "px4", ""), {})
    monkeypatch.chdir(tmp_path)
    specs = sitl.plan_instances(px4, load_mission(DEMO), Path("run") / "sitl", instance_base=7)
    for spec in specs:
        assert Path(spec.argv[0]) == tmp_path / "run" / "sitl" / sitl.PX4_BIN_DIR / "px4"


# --------------------------------------------------------------------- the fleet, stand-in firmware


def in_sessions(sids: set[int]) -> list[int]:
    """Live processes (not zombies) whose session is one of ``sids``."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if fields[0] != "Z" and int(fields[3]) in sids:
            found.append(int(stat.parent.name))
    return found


async def test_fleet_stops_every_instance_even_one_that_ignores_sigterm(tmp_path: Path) -> None:
    # instance 0 exits on SIGTERM, instance 1 ignores it (SIGKILL after the grace), 2 forks a child
    fw_dir = fake_firmware(
        tmp_path / "ac",
        "arducopter",
        'case "$*" in *"--instance 41 "*) trap "" TERM;; *"--instance 42 "*) sleep 300 & ;; esac\n'
        "echo booted; exec sleep 300\n",
    )
    fw = sitl.find_firmware("arducopter", fw_dir, {})
    mission = load_mission(DEMO)
    specs = sitl.plan_instances(
        fw, mission, tmp_path / "sitl", instance_base=40, start_time_s=sitl.next_start_second()
    )
    fleet = sitl.SitlFleet(specs, grace_s=1.0)
    async with fleet:
        pids = fleet.running()
        assert len(pids) == 3
        for spec in specs:
            assert (spec.workdir / "pid").read_text().strip() in {str(p) for p in pids}
            assert "--home " + spec.home.ardupilot in (spec.workdir / "cmdline").read_text()
            assert os.getsid(int((spec.workdir / "pid").read_text())) != os.getsid(0)
        with pytest.raises(RuntimeError, match="re-entrant"):
            await fleet.__aenter__()
    assert fleet.running() == []
    assert in_sessions(set(pids)) == []  # the instances and the child one of them forked
    assert not any((spec.workdir / "pid").exists() for spec in specs)


async def test_an_instance_that_dies_at_boot_is_reported_with_its_log(tmp_path: Path) -> None:
    fw_dir = fake_firmware(tmp_path / "ac", "arducopter", "echo 'SITL: no model'; exit 3\n")
    fw = sitl.find_firmware("arducopter", fw_dir, {})
    specs = sitl.plan_instances(
        fw, load_mission(DEMO), tmp_path / "sitl", instance_base=48,
        start_time_s=sitl.next_start_second(),
    )  # fmt: skip
    async with sitl.SitlFleet(specs) as fleet:
        with pytest.raises(PeerError, match=r"instance 48 .*exited with status 3 .*no model"):
            await fleet.wait_ready(timeout_s=20.0)


def test_px4_runs_through_links_that_work_in_a_copied_build(tmp_path: Path) -> None:
    fw_dir = fake_firmware(tmp_path / "px4", "px4", "exit 0\n")
    bin_dir = tmp_path / "sitl" / sitl.PX4_BIN_DIR
    sitl.link_px4_commands(fw_dir / "bin" / "px4", bin_dir)
    sitl.link_px4_commands(fw_dir / "bin" / "px4", bin_dir)  # again: a second run's
    # px4-param was a plain file holding the link text; now it runs the binary
    assert (bin_dir / "px4-param").resolve() == (fw_dir / "bin" / "px4").resolve()
    assert os.access(bin_dir / "px4-param", os.X_OK)
    assert (bin_dir / "px4-alias.sh").read_text() == "# aliases\n"
    assert (bin_dir / "px4").resolve() == (fw_dir / "bin" / "px4").resolve()


async def test_an_instance_that_never_answers_times_out_naming_what_was_missing(
    tmp_path: Path,
) -> None:
    fw_dir = fake_firmware(tmp_path / "ac", "arducopter", "exec sleep 300\n")
    fw = sitl.find_firmware("arducopter", fw_dir, {})
    specs = sitl.plan_instances(
        fw, load_mission(DEMO), tmp_path / "sitl", instance_base=43,
        start_time_s=sitl.next_start_second(),
    )[:1]  # fmt: skip
    async with sitl.SitlFleet(specs, grace_s=1.0) as fleet:
        with pytest.raises(WaitTimeout, match="instance 43 .*not ready within 1 s; no HEARTBEAT"):
            await fleet.wait_ready(timeout_s=1.0)
    assert fleet.running() == []


# -------------------------------------------------------------------------- iapf run --sim (bad use)


@pytest.mark.parametrize(
    ("args", "env", "expected"),
    [
        (["--sim", "arducopter"], {}, "IAPF_ARDUCOPTER_SITL"),
        (["--sim", "px4", "--px4", "/nonexistent"], {}, "no executable /nonexistent/bin/px4"),
        (["--sim", "px4", "--speedup", "3"], {}, "real time"),
        (["--sim", "px4", "--speedup", "max"], {}, "real time"),
        (["--sim", "px4", "--no-lockstep"], {}, "real time"),
        (["--no-lockstep", "--speedup", "max"], {}, "max needs lockstep"),
        (["--sim", "px4", "--autopilot", "ardupilot"], {}, "contradicts"),
        (["--sim", "arducopter", "--link", "mavsdk"], {}, "PX4 only"),
        (["--arducopter", "/x"], {}, "--sim arducopter"),
        (["--sim", "px4", "--sitl-instance-base", "8"], {"IAPF_PX4_SITL": "FW"}, "above 9"),
    ],
)
def test_run_sim_refuses_bad_options_with_exit_2(
    tmp_path: Path, args: list[str], env: dict[str, str], expected: str
) -> None:
    fw = fake_firmware(tmp_path / "px4", "px4", "exit 0\n")
    environ = {k: v for k, v in os.environ.items() if not k.startswith("IAPF_")}
    environ.update({k: v.replace("FW", str(fw)) for k, v in env.items()})
    out = subprocess.run(
        [sys.executable, "-m", "companion", "run", str(DEMO), "--out", str(tmp_path / "r"), *args],
        capture_output=True, text=True, cwd=ROOT, env=environ, timeout=60,
    )  # fmt: skip
    assert out.returncode == 2, out.stderr
    assert expected in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def test_run_help_names_the_same_variables_as_the_launcher() -> None:
    from companion.cli import run

    assert run.ENV_VARS == sitl.ENV_VARS


# ---------------------------------------------------------------------------------- iapf report


@pytest.fixture(scope="module")
def emulator_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("run") / "demo"
    # lockstep: as fast as the machine allows, at most 5x
    proc = iapf("run", str(DEMO), "--speedup", "5", "--out", str(out), "--no-plots", timeout_s=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return out


def summary(folder: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads((folder / "summary.json").read_text())
    return data


SAME_KEYS = ("reached", "collisions", "truth", "min_separation_m", "final_distance_to_target_m",
             "path_length_m", "time_to_goal_s", "escape_method")  # fmt: skip


@pytest.mark.timeout(400)  # the first one flies the demo (emulator_run)
def test_run_records_the_mission_and_report_rebuilds_the_same_summary(emulator_run: Path) -> None:
    record = json.loads((emulator_run / "run.json").read_text())
    assert record["mission"] == str(DEMO) and record["sim"] == "emulator"
    assert (emulator_run / "mission.yaml").read_text() == DEMO.read_text()
    before = summary(emulator_run)
    for name in ("summary.json", "trajectory.npz", "trajectory.csv"):
        (emulator_run / name).unlink()
    out = iapf("report", str(emulator_run))
    assert out.returncode == 0, out.stdout + out.stderr
    after = summary(emulator_run)
    assert after["producer"] == "iapf report"
    assert after["companion_outcome"] == {"L": "success", "F1": "success", "F2": "success"}
    for key in SAME_KEYS:
        assert after[key] == before[key], key
    assert (emulator_run / "trajectory.npz").exists() and "top_view.png" in after["files"]
    assert (emulator_run / "top_view.png").stat().st_size > 0


@pytest.mark.timeout(400)  # the first one flies the demo (emulator_run)
def test_report_of_a_field_flight_needs_the_mission(emulator_run: Path, tmp_path: Path) -> None:
    # a field flight: only the companions' log folders, no record of the run
    field = tmp_path / "field"
    shutil.copytree(emulator_run / "vehicles", field / "vehicles")
    out = iapf("report", str(field), "--no-plots")
    assert out.returncode == 2
    assert "--mission" in out.stderr and len(out.stderr.strip().splitlines()) == 1
    out = iapf("report", str(field), "--mission", str(DEMO), "--no-plots")
    assert out.returncode == 0, out.stdout + out.stderr
    assert summary(field)["reached"] is True and summary(field)["mission_file"] == str(DEMO)
    shutil.rmtree(field / "vehicles" / "L")  # without the leader's log there is no go phase
    assert iapf("report", str(field), "--mission", str(DEMO)).returncode == 1
    assert iapf("report", str(tmp_path / "nowhere"), "--mission", str(DEMO)).returncode == 2


# ------------------------------------------------------------------- iapf run --sim: the stop paths


async def start_sim_run(tmp_path: Path, base: int) -> tuple[asyncio.subprocess.Process, list[int]]:
    """`iapf run --sim arducopter` on stand-in firmware that never answers; its instance pids."""
    fw = fake_firmware(tmp_path / "ac", "arducopter", "exec sleep 300\n")
    out = tmp_path / "run"
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "companion", "run", str(DEMO), "--sim", "arducopter",
        "--arducopter", str(fw), "--sitl-instance-base", str(base), "--out", str(out),
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT, cwd=ROOT,
    )  # fmt: skip
    pid_files = [out / "sitl" / f"i{base + k}" / "pid" for k in range(3)]
    await wait_until(lambda: all(p.exists() for p in pid_files), 20.0, "three SITL pid files")
    return proc, [int(p.read_text()) for p in pid_files]


async def test_ctrl_c_while_sitl_boots_stops_every_instance_and_exits_130(tmp_path: Path) -> None:
    proc, pids = await start_sim_run(tmp_path, base=44)
    assert len(in_sessions(set(pids))) == 3
    proc.send_signal(signal.SIGINT)
    async with asyncio.timeout(30):
        out, _ = await proc.communicate()
    assert proc.returncode == 130, out.decode()
    assert in_sessions(set(pids)) == []


async def test_a_killed_run_takes_its_sitl_instances_with_it(tmp_path: Path) -> None:
    proc, pids = await start_sim_run(tmp_path, base=47)
    proc.kill()  # no cleanup code runs: the kernel's parent-death signal ends the instances
    await proc.wait()
    await wait_until(lambda: in_sessions(set(pids)) == [], 10.0, "the instances to exit")
