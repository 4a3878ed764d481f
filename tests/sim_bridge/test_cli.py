"""`python -m sim_bridge` / `iapf emulate`: bad options and bad mission files -> one line, exit 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests.sim_bridge.mavclient import REPO_ROOT


def _run(*args: str, module: str = "sim_bridge") -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", module, *args],
        capture_output=True,
        text=True,
        timeout=30,
        cwd=REPO_ROOT,
    )


def _mission(tmp_path: Path, text: str) -> str:
    path = tmp_path / "m.yaml"
    path.write_text(text)
    return str(path)


GOOD = """
origin: {lat_deg: 47.4, lon_deg: 8.5, alt_m: 400}
vehicles:
  - {id: L, start_m: [0, 0, 20]}
  - {id: F1, start_m: [-8.66, -5, 20]}
"""
ALIAS_BOMB = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
    f"{c}: &{c} [*{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}]\n"
    for p, c in zip("abcdefgh", "bcdefghi", strict=True)
)


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--vehicles", "0"], "--vehicles"),
        (["--vehicles", "two"], "--vehicles"),
        (["--speedup", "0"], "--speedup"),
        (["--speedup", "max"], "needs --lockstep"),
        (["--speedup", "fast", "--lockstep"], "--speedup"),
        (["--lockstep", "--lockstep-wait-s", "0"], "--lockstep-wait-s"),
        (["--autopilot", "inav"], "--autopilot"),
        (["--origin", "47.4,8.5"], "--origin"),
        (["--origin", "95,8.5,400"], "--origin"),
        (["--loss", "1.5"], "--loss"),
        (["--wind", "-3"], "--wind"),
        (["--base-port", "70000"], "--base-port"),
        (["--physics-hz", "100"], "--physics-hz"),
        (["--vehicles", "2", "--mission", "x.yaml"], "--mission"),
        (["--mission", "/nonexistent/m.yaml"], "/nonexistent/m.yaml"),
        (["--fidelity", "exact"], "--fidelity"),
        (["--boot-s", "10", "--ekf-origin-s", "20"], "--ekf-origin-s"),
        (["--clock-offsets-s", "0,one"], "--clock-offsets-s"),
        (["--clock-offsets-s", "0,1,2", "--vehicles", "2"], "--clock-offsets-s"),
        (["--tcp", "70000"], "--tcp"),
        (["--drop-first", "MISSION_REQUEST_INT,MISION_ACK"], "--drop-first: 'MISION_ACK'"),
    ],
)
def test_bad_options_are_one_line_exit_2(args: list[str], needle: str) -> None:
    out = _run(*args)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    assert needle in lines[0]
    assert "Traceback" not in out.stderr


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("vehicles: [{id: L, start_m: [0, 0, 20]}]\n", "origin"),
        (
            "origin: {lat_deg: 47.4, lon_deg: 8.5}\nvehicles: [{id: L, start_m: [0, 0, 1]}]\n",
            "alt_m",
        ),
        ("origin: {lat_deg: 47.4, lon_deg: 8.5, alt_m: 4}\n", "vehicles"),
        (GOOD.replace("[-8.66, -5, 20]", "[-8.66, -5]"), "vehicles[1].start_m"),
        (GOOD.replace("F1", "L"), "vehicles[1].id"),
        (GOOD.replace("id: F1", "id: 'bad id'"), "vehicles[1].id"),
        ("origin: [1, 2\n", "not valid YAML"),
        ("- just a list\n", "mapping"),
        # hostile files (docs/security-mavlink.md): refused before they cost time or memory
        (ALIAS_BOMB, "line 2, column 8: YAML aliases (*a) are not allowed"),
        ("[" * 10_000 + "]" * 10_000, "line 1, column 65: expected at most 64 levels"),
        ("[" + ",".join(["1"] * 100_001) + "]", "expected at most 100000 YAML values"),
        ("a: " + "x" * (1 << 20), "larger than 1024 KiB"),
        ("origin: {lat_deg: " + "1" * 5000 + "}\n", "a value cannot be read"),
        (GOOD.replace("47.4", ".nan"), "origin.lat_deg: expected a number"),
        (GOOD.replace("-5, 20]", "-5, .inf]"), "vehicles[1].start_m"),
        ("!!python/object/apply:os.system [ls]\n", "not valid YAML"),
    ],
    ids=lambda v: v[:24] if isinstance(v, str) else None,
)
def test_bad_mission_files_name_the_field(tmp_path: Path, text: str, needle: str) -> None:
    path = _mission(tmp_path, text)
    out = _run("--mission", path)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    assert needle in lines[0] and path in lines[0]


def test_help_lists_the_options() -> None:
    out = _run("--help")
    assert out.returncode == 0
    for opt in (
        "--vehicles",
        "--mission",
        "--autopilot",
        "--base-port",
        "--gcs-port",
        "--speedup",
        "--origin",
        "--seed",
        "--loss",
        "--latency-ms",
        "--gps-noise-m",
        "--wind",
    ):
        assert opt in out.stdout


def test_iapf_emulate_hands_over_to_the_emulator() -> None:
    out = _run("emulate", "--vehicles", "0", module="companion")
    assert out.returncode == 2
    assert "--vehicles" in out.stderr
