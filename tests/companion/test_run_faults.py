"""`iapf run` takes `iapf emulate`'s fault options, from its command line or the mission's
sim.faults, and passes them to the emulator it starts."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from companion.cli import build_parser
from companion.cli.run import emulator_fault_args
from companion.mission import load_mission

ROOT = Path(__file__).resolve().parents[2]
DEMO = ROOT / "missions" / "demo.yaml"


def faults_of(
    argv: list[str], faults: dict[str, float] | None, tmp_path: Path
) -> tuple[str, ...] | str:
    path = DEMO
    if faults is not None:
        doc = yaml.safe_load(DEMO.read_text())
        doc.setdefault("sim", {})["faults"] = faults
        path = tmp_path / "m.yaml"
        path.write_text(yaml.safe_dump(doc))
    args = build_parser().parse_args(["run", str(path), *argv])
    return emulator_fault_args(args, load_mission(path))


def test_no_faults_pass_nothing(tmp_path: Path) -> None:
    assert faults_of([], None, tmp_path) == ()


def test_the_command_line_overrides_the_mission(tmp_path: Path) -> None:
    faults = {"latency_ms": 100.0, "jitter_ms": 20.0, "wind_m_s": 10.0, "gust_m_s": 4.0}
    out = faults_of(["--latency-ms", "250", "--loss", "0.2"], faults, tmp_path)
    assert out == (
        "--loss", "0.2", "--latency-ms", "250", "--jitter-ms", "20", "--gust-m-s", "4",
        "--wind", "10,270",
    )  # fmt: skip


def test_clock_offsets_pass_by_vehicle_order(tmp_path: Path) -> None:
    assert faults_of([], {"clock_offsets_s": [0.0, 0.3]}, tmp_path) == (
        "--clock-offsets-s", "0,0.3",
    )  # fmt: skip
    assert faults_of(["--clock-offsets-s", "0,0.25,-1.5"], None, tmp_path) == (
        "--clock-offsets-s", "0,0.25,-1.5",
    )  # fmt: skip
    assert faults_of(["--clock-offsets-s", "0,0,0,1"], None, tmp_path) == (
        "--clock-offsets-s: 4 values for 3 vehicles"
    )
    with pytest.raises(SystemExit):  # argparse's usage error, exit 2
        build_parser().parse_args(["run", str(DEMO), "--clock-offsets-s", "0,x"])


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["--loss", "1.5"], "--loss 1.5: Input should be less than 1"),
        (["--latency-ms", "-1"], "--latency-ms -1.0: Input should be greater than or equal to 0"),
        (["--sim", "px4", "--px4", "/nonexistent", "--wind-m-s", "3"], "are emulator options"),
    ],
)
def test_bad_faults_are_one_line_and_exit_2(argv: list[str], expected: str) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "companion", "run", str(DEMO), *argv],
        capture_output=True, text=True, cwd=ROOT, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0], proc.stderr
