"""Issue 10, item 8: the rough edges a new user hit, each tried as the issue describes it."""

from __future__ import annotations

import argparse
import io
import json
import subprocess
import sys
from pathlib import Path

import pytest
from rich.console import Console

from companion.cli import build_parser
from companion.cli.check import REALTIME_VEHICLES_EMBEDDED, REALTIME_VEHICLES_MOSQUITTO
from companion.cli.common import HelpFormatter
from companion.mavlink.url import parse_link_url
from companion.mission import load_mission
from tests.support import MOSQUITTO_DIRS, mosquitto_binary

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "missions" / "demo.yaml"


def iapf(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "companion", *args],
        capture_output=True, text=True, cwd=cwd, timeout=120,
    )  # fmt: skip


def one_line_exit_2(r: subprocess.CompletedProcess[str], needle: str) -> None:
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert needle in r.stderr, r.stderr


@pytest.mark.parametrize("command", ["simulate", "run"])
def test_out_on_an_existing_file_is_one_line_exit_2_before_any_work(
    tmp_path: Path, command: str
) -> None:
    taken = tmp_path / "taken"
    taken.write_text("keep me\n")
    r = iapf(command, str(DEMO), "--out", str(taken), "--no-plots")
    one_line_exit_2(r, f"--out {taken}: exists and is not a folder")
    assert taken.read_text() == "keep me\n"
    assert "swarm broker" not in r.stdout  # `iapf run` started nothing


@pytest.mark.parametrize("command", ["simulate", "run"])
def test_out_in_an_unwritable_place_is_one_line_exit_2(tmp_path: Path, command: str) -> None:
    a_file = tmp_path / "file"
    a_file.write_text("")
    for where in (a_file / "sub", Path("/proc/iapf-cannot-be-here")):
        r = iapf(command, str(DEMO), "--out", str(where), "--no-plots")
        one_line_exit_2(r, f"--out {where}: cannot write there")


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    raise AssertionError("no subcommands")


@pytest.mark.parametrize("name", sorted(set(_subparsers()) - {"emulate"}))
def test_every_option_has_help_with_its_default_and_unit(name: str) -> None:
    sub = _subparsers()[name]
    text = sub.format_help()
    for action in sub._actions:
        if not action.option_strings or action.dest == "help":
            continue
        opt = action.option_strings[-1]
        assert action.help, f"iapf {name} {opt} has no help"
        takes_value = action.nargs != 0
        if takes_value and not action.required:
            template = HelpFormatter("x")._get_help_string(action) or ""
            shown = template.replace("%(default)s", str(action.default))
            assert "default" in shown, f"iapf {name} {opt}: no default in {shown!r}"
        if action.type is float:
            assert "[" in action.help and "]" in action.help, f"iapf {name} {opt}: no [unit]"
    assert "usage: iapf " + name in text


def test_run_options_the_issue_names_have_help() -> None:
    text = " ".join(_subparsers()["run"].format_help().split())
    assert "--escape {none,rotating} local-minimum escape" in text
    assert "--link {pymavlink,mavsdk} the companions' MAVLink backend" in text
    assert "--autopilot {px4,ardupilot} the autopilot the emulator speaks like" in text
    assert "--no-plots skip the PNG plots" in text
    assert "--rate RATE companion control rate [Hz] (default: 25.0)" in text


def test_every_emulate_option_has_help_with_its_default() -> None:
    from sim_bridge.config import parser

    p = parser()
    for action in p._actions:
        if not action.option_strings or action.dest == "help":
            continue
        opt = action.option_strings[-1]
        assert action.help, f"iapf emulate {opt} has no help"
        if action.nargs != 0:
            shown = p._get_formatter()._get_help_string(action) or ""
            assert "default" in shown, f"iapf emulate {opt}: no default in {shown!r}"


def test_emulate_help_names_iapf_emulate() -> None:
    r = iapf("emulate", "--help")
    assert r.returncode == 0
    assert r.stdout.startswith("usage: iapf emulate"), r.stdout[:80]
    bad = iapf("emulate", "--no-such-option")
    assert bad.returncode == 2 and "iapf emulate: error:" in bad.stderr


def test_live_view_shows_the_broker_url_and_units() -> None:
    from companion.fly.supervisor import Progress

    prog = Progress(load_mission(DEMO))
    prog.broker_url = "mqtt://127.0.0.1:18830"
    buf = io.StringIO()
    Console(file=buf, width=140).print(prog.table(3.0))
    text = buf.getvalue()
    assert "broker mqtt://127.0.0.1:18830" in text
    assert "t =   3.0 s (wall)" in text
    for unit in ("x [m]", "z [m]", "|v| [m/s]", "slot err [m]"):
        assert unit in text


def test_interrupted_run_stop_reason_and_verdict(tmp_path: Path) -> None:
    from companion.fly.supervisor import RunOptions, Supervisor

    sup = Supervisor(load_mission(DEMO), RunOptions(mission_path=DEMO, out_dir=tmp_path))
    sup.console = Console(file=io.StringIO(), width=120)
    assert sup.stop_reason() == "companions exited"
    sup.timed_out = True
    assert sup.stop_reason() == "timeout"
    sup.interrupted = True
    assert sup.stop_reason() == "interrupted"
    rc = sup._report({vid: tmp_path / vid for vid in ("L", "F1", "F2")}, {}, 1.0)
    said = sup.console.file.getvalue()  # type: ignore[attr-defined]
    assert rc == 130
    assert "interrupted" in said and "FAILED" not in said


def test_summary_json_has_stop_reason_and_rounded_numbers(tmp_path: Path) -> None:
    r = iapf("simulate", str(DEMO), "--out", str(tmp_path), "--no-plots")
    assert r.returncode == 0, r.stderr
    text = (tmp_path / "summary.json").read_text()
    summary = json.loads(text)
    assert summary["stop_reason"] == "arrived"
    floats = [v for v in summary.values() if isinstance(v, float)]
    # significant digits (leading zeros of a value under 1 are not: the leader ends mm away)
    digits = [repr(v).replace("-", "").replace(".", "").lstrip("0") for v in floats]
    assert floats and all(len(d) <= 8 for d in digits)


def _demo_with(tmp_path: Path, **replace: str) -> Path:
    text = DEMO.read_text()
    for old, new in replace.items():
        text = text.replace(old, new)
    path = tmp_path / "m.yaml"
    path.write_text(text)
    return path


def test_the_docs_defaults_obstacles_empty_and_escape_none_are_accepted(tmp_path: Path) -> None:
    path = _demo_with(
        tmp_path,
        **{
            "obstacles:\n  balls:\n    - {center_m: [40.0, 3.0, 15.0], radius_m: 5.0}\n": (
                "obstacles: []\n"
            ),
            "escape: {method: rotating}": "escape: none",
        },
    )
    mission = load_mission(path)
    assert mission.balls == () and mission.escape.method == "none"
    r = iapf("check", str(path))
    assert r.returncode == 0 and "ok (3 vehicles, 0 obstacles)" in r.stdout


def test_a_wrong_section_type_names_no_pydantic_class(tmp_path: Path) -> None:
    path = _demo_with(tmp_path, **{"graph: {kind: complete}": "graph: 3"})
    r = iapf("check", str(path))
    one_line_exit_2(r, "graph: expected a mapping (got 3)")
    assert "instance of" not in r.stderr and "Graph" not in r.stderr


def _line_of(n: int) -> str:
    vehicles = "".join(f"  - {{id: V{i}, start_m: [0.0, {4.0 * i}, 15.0]}}\n" for i in range(n))
    slots = "".join(
        f"    - {{vehicle: V{i}, offset_m: [0.0, {4.0 * i}, 0.0]}}\n" for i in range(1, n)
    )
    return (
        "schema_version: 1\nname: line\norigin: {lat_deg: 47.4, lon_deg: 8.5, alt_m: 488.0}\n"
        f"vehicles:\n{vehicles}leader: V0\ntarget_m: [50.0, 0.0, 15.0]\n"
        f"formation:\n  heading: fixed\n  heading_deg: 0.0\n  slots:\n{slots}"
    )


@pytest.mark.parametrize(
    ("n", "needle"),
    [
        (REALTIME_VEHICLES_EMBEDDED, None),
        (REALTIME_VEHICLES_EMBEDDED + 1, "use --broker with mosquitto"),
        (REALTIME_VEHICLES_MOSQUITTO + 1, "above the 20 that fly in real time with mosquitto"),
    ],
)
def test_check_warns_above_the_documented_realtime_limits(
    tmp_path: Path, n: int, needle: str | None
) -> None:
    path = tmp_path / "line.yaml"
    path.write_text(_line_of(n))
    r = iapf("check", str(path))
    assert r.returncode == 0, r.stderr
    if needle is None:
        assert "warning" not in r.stderr
    else:
        assert f"{path}: warning: {n} vehicles" in r.stderr and needle in r.stderr


@pytest.mark.parametrize(
    ("text", "scheme", "where"),
    [
        ("udp:0.0.0.0:14550", "udpin", ("0.0.0.0", 14550)),
        ("udpin:127.0.0.1:14540", "udpin", ("127.0.0.1", 14540)),
        ("udpout:192.168.1.20:14550", "udpout", ("192.168.1.20", 14550)),
        ("tcp:127.0.0.1:5760", "tcpout", ("127.0.0.1", 5760)),
        ("/dev/ttyUSB0,57600", "serial", ("/dev/ttyUSB0", 57600)),
        ("/dev/ttyACM0", "serial", ("/dev/ttyACM0", 57600)),
    ],
)
def test_pymavlink_connection_strings_are_accepted(
    text: str, scheme: str, where: tuple[str, int]
) -> None:
    u = parse_link_url(text)
    assert u.scheme == scheme
    assert (u.device, u.baud) == where if scheme == "serial" else (u.host, u.port) == where


def test_a_bad_pymavlink_string_is_named_as_written() -> None:
    from companion.errors import UsageError

    with pytest.raises(UsageError, match=r"'udp:14550'.*pymavlink's udp:HOST:PORT"):
        parse_link_url("udp:14550")


def test_companion_takes_a_pymavlink_string() -> None:
    r = iapf("companion", "--mission", str(DEMO), "--vehicle", "F9", "--connect",
             "udp:127.0.0.1:14540", "--broker", "mqtt://127.0.0.1:1883", "--insecure")  # fmt: skip
    one_line_exit_2(r, "'F9': not in mission")  # the URL passed; the vehicle id did not


def test_mosquitto_is_found_in_sbin() -> None:
    found = mosquitto_binary()
    in_sbin = [Path(d) / "mosquitto" for d in MOSQUITTO_DIRS if (Path(d) / "mosquitto").exists()]
    if in_sbin:
        assert found is not None
    else:
        pytest.skip("no mosquitto in /usr/sbin on this machine")


def test_readme_says_venv_and_python_311() -> None:
    head = (ROOT / "README.md").read_text()[:1500]
    assert "python3 -m venv" in head and "Python ≥ 3.11" in head


def test_docs_emulator_examples_name_missions_that_exist() -> None:
    import re

    for doc in (ROOT / "docs").glob("*.md"):
        for name in re.findall(r"missions/[A-Za-z0-9_]+\.yaml", doc.read_text()):
            assert (ROOT / name).is_file(), f"{doc.name} names {name}"


def test_the_half_angle_slot_rule_is_explained_in_shipped_docs() -> None:
    text = (ROOT / "docs" / "missions.md").read_text()
    assert "Why θ/2" in text and "triangular lattice" in text


def test_simulate_shows_progress_on_a_terminal(tmp_path: Path) -> None:
    import os

    env = {**os.environ, "TTY_COMPATIBLE": "1", "COLUMNS": "160"}
    r = subprocess.run(
        [sys.executable, "-m", "companion", "simulate", str(DEMO), "--out", str(tmp_path),
         "--no-plots"],
        capture_output=True, text=True, cwd=ROOT, timeout=120, env=env,
    )  # fmt: skip
    assert r.returncode == 0
    assert "simulating demo" in r.stderr and "(simulated)" in r.stderr
    assert "leader to target" in r.stderr


def test_the_emulator_is_given_every_vehicle_of_a_lattice_mission(tmp_path: Path) -> None:
    """`iapf run missions/lattice_50.yaml` exited 2: the file lists only the leader, and the
    emulator read the file, so the signing key of F1 named a vehicle it did not have. The
    supervisor now writes the resolved vehicles for it; sim_bridge reads them as a mission."""
    from companion.fly.supervisor import _emulator_vehicles
    from sim_bridge.config import load_mission as emulator_mission

    mission = load_mission(ROOT / "missions" / "lattice_50.yaml")
    path = tmp_path / "emulator_vehicles.yaml"
    path.write_text(_emulator_vehicles(mission))
    origin, ids, starts = emulator_mission(path)
    assert ids == mission.vehicle_ids and len(ids) == 50
    assert starts.tolist() == [list(v.start_m) for v in mission.vehicles]
    assert (origin.lat_deg, origin.lon_deg, origin.alt_m) == (
        mission.origin.lat_deg, mission.origin.lon_deg, mission.origin.alt_m,
    )  # fmt: skip
