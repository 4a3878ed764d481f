"""`iapf simulate` end to end: exit status, summary keys, data file and plots on the paper mission."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companion.report.datafile import load_trajectory
from tests.report.test_plots import png_size

REPO = Path(__file__).resolve().parents[2]
MISSION = REPO / "missions" / "paper_local_minimum.yaml"

ISSUE_KEYS = {
    "reached",
    "time_to_goal_s",
    "path_length_m",
    "min_separation_m",
    "min_clearance_m",
    "collisions",
    "max_tracking_error_m",
    "final_tracking_error_m",
    "escape_activations",
    "sim_time_s",
    "wall_time_s",
}


def iapf(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "companion", "simulate", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=100,
    )


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[int, Path, str]]:
    """Both escape methods on the local-minimum mission, once for the whole module."""
    out: dict[str, tuple[int, Path, str]] = {}
    for method, extra in (("rotating", []), ("none", ["--no-plots"])):
        d = tmp_path_factory.mktemp(method)
        done = iapf(str(MISSION), "--escape", method, "--out", str(d), *extra)
        assert "Traceback" not in done.stderr, done.stderr
        out[method] = (done.returncode, d, done.stdout)
    return out


def _summary(d: Path) -> dict[str, object]:
    data: dict[str, object] = json.loads((d / "summary.json").read_text())
    return data


def test_rotating_reaches_the_target_exit_0(runs: dict[str, tuple[int, Path, str]]) -> None:
    code, d, stdout = runs["rotating"]
    assert code == 0
    s = _summary(d)
    assert set(s) >= ISSUE_KEYS
    assert s["reached"] is True
    assert s["collisions"] == 0
    assert isinstance(s["time_to_goal_s"], float) and s["time_to_goal_s"] > 0
    assert isinstance(s["final_tracking_error_m"], float) and s["final_tracking_error_m"] < 0.5
    assert isinstance(s["escape_activations"], int) and s["escape_activations"] >= 1
    assert s["escape_method"] == "rotating"
    assert "reached" in stdout and "success" in stdout


def test_plain_apf_stalls_exit_1(runs: dict[str, tuple[int, Path, str]]) -> None:
    code, d, stdout = runs["none"]
    assert code == 1
    s = _summary(d)
    assert set(s) >= ISSUE_KEYS
    assert s["reached"] is False
    assert s["time_to_goal_s"] is None
    assert s["escape_activations"] == 0
    assert "NOT reached" in stdout
    # the leader stopped short of the ball on the line (centre x 70, radius 10)
    tr, _ = load_trajectory(d / "trajectory.npz")
    assert tr.q_m[-1, tr.leader, 0] < 70.0 - 10.0
    assert not list(d.glob("*.png"))  # --no-plots


def test_report_folder_holds_data_and_plots(runs: dict[str, tuple[int, Path, str]]) -> None:
    _, d, _ = runs["rotating"]
    s = _summary(d)
    tr, meta = load_trajectory(d / "trajectory.npz")
    assert meta["mission"] == "paper_local_minimum"
    assert tr.vehicle_ids == ("L", "F1", "F2", "F3", "F4", "F5")
    assert tr.q_m.shape == (tr.n_samples, 6, 3)
    assert s["n_samples"] == tr.n_samples
    assert s["sim_time_s"] == pytest.approx(float(tr.t_s[-1] - tr.t_s[0]))
    # the summary's leader path is the npz's leader polyline
    legs = np.linalg.norm(np.diff(tr.q_m[:, tr.leader], axis=0), axis=-1)
    assert s["path_length_m"] == pytest.approx(float(legs.sum()), rel=1e-5)  # 6 digits kept
    assert (d / "trajectory.csv").read_text().startswith("t_s,vehicle,is_leader,x_m,y_m,z_m")
    for name in ("trajectories_3d.png", "tracking_errors.png", "top_view.png", "escape.png"):
        w, h = png_size(d / name)
        assert w >= 300 and h >= 100
        assert name in s["files"]  # type: ignore[operator]


def test_default_out_dir_is_runs_name_escape(tmp_path: Path) -> None:
    done = iapf(str(MISSION), "--escape", "none", "--no-plots", cwd=tmp_path)
    assert done.returncode == 1
    assert (tmp_path / "runs" / "paper_local_minimum-none" / "summary.json").exists()


def test_bad_file_is_one_line_per_problem_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("schema_version: 1\nname: has space\nvehicles: 3\n")
    done = iapf(str(bad), "--out", str(tmp_path / "out"))
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) >= 3
    assert all(line.startswith(f"{bad}: ") for line in lines)
    assert any("name:" in line for line in lines)
    assert "Traceback" not in done.stderr
    assert not (tmp_path / "out").exists()
    missing = iapf(str(tmp_path / "nope.yaml"))
    assert missing.returncode == 2
    assert missing.stderr.count("\n") == 1 and "nope.yaml" in missing.stderr
