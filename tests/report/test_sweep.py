"""`iapf sweep`: random fields of the asked density, one row per run, the same rows whatever
the number of worker processes, a table per family, and clear errors on bad input."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

from companion.mission import parse_mission
from companion.report.sweep import ROW_KEYS, Field, aggregate, scenario
from tests.core.helpers import mission_dict

REPO = Path(__file__).resolve().parents[2]


def iapf(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "companion", "sweep", *args],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=110,
    )


def small_mission(tmp_path: Path) -> Path:
    """Three vehicles, 60 m to fly, one explicit ball off the line."""
    d = mission_dict(
        name="small",
        target_m=[60.0, 0.0, 30.0],
        obstacles={"balls": [{"center_m": [30.0, 25.0, 30.0], "radius_m": 2.0}]},
    )
    path = tmp_path / "small.yaml"
    path.write_text(yaml.safe_dump(d, sort_keys=False))
    return path


def test_ball_count_fills_the_asked_volume_fraction() -> None:
    field = Field((0.0, 0.0, 0.0), (100.0, 50.0, 20.0), (3.0, 3.0), 5.0)
    ball = 4.0 / 3.0 * math.pi * 27.0
    assert field.count_for(0.05) == round(0.05 * 100_000 / ball)
    assert field.count_for(0.0) == 0
    wide = Field((0.0, 0.0, 0.0), (100.0, 50.0, 20.0), (3.0, 9.0), 5.0)
    # E[r^3] for r uniform in [3, 9] is 270 m^3
    assert wide.count_for(0.1) == round(0.1 * 100_000 / (4.0 / 3.0 * math.pi * 270.0))


def test_scenarios_keep_the_explicit_balls_and_draw_a_field_per_seed(tmp_path: Path) -> None:
    doc = yaml.safe_load(small_mission(tmp_path).read_text())
    field = Field((10.0, -15.0, 22.0), (50.0, 15.0, 38.0), (2.0, 4.0), 5.0)
    a = parse_mission(scenario(doc, field, 0.03, 1))
    b = parse_mission(scenario(doc, field, 0.03, 2))
    n = field.count_for(0.03)
    assert n > 0 and len(a.balls) == len(b.balls) == n + 1
    assert a.balls[0].center_m == (30.0, 25.0, 30.0)  # the explicit ball, first
    assert [x.center_m for x in a.balls[1:]] != [x.center_m for x in b.balls[1:]]
    again = parse_mission(scenario(doc, field, 0.03, 1))
    assert [x.center_m for x in again.balls] == [x.center_m for x in a.balls]
    assert len(parse_mission(scenario(doc, field, 0.0, 1)).balls) == 1


def _row(**kw: Any) -> dict[str, Any]:
    row: dict[str, Any] = dict.fromkeys(ROW_KEYS)
    row.update(collisions=0, reached=True, success=True, strict_reached=True, escape="rotating")
    row.update(kw)
    return row


def test_aggregate_counts_successes_collisions_and_percentiles_per_family() -> None:
    rows = [
        _row(density=0.05, path_length_ratio=1.0, stop_reason="arrived"),
        _row(density=0.05, path_length_ratio=1.2, stop_reason="arrived", strict_reached=False),
        _row(
            density=0.05,
            reached=False,
            success=False,
            strict_reached=False,
            collisions=2,
            stop_reason="stalled",
        ),
        _row(density=0.05, escape="none", path_length_ratio=1.1, stop_reason="arrived"),
        _row(density=0.1, success=False, reached=False, error="placed only 3 of 9 balls"),
    ]
    by = {(f["density"], f["escape"]): f for f in aggregate(rows)}
    f = by[(0.05, "rotating")]
    assert (f["runs"], f["success"], f["strict_reached"]) == (3, 2, 1)
    assert f["success_rate"] == pytest.approx(2 / 3)
    assert (f["runs_with_collision"], f["collisions"]) == (1, 2)
    assert f["path_ratio_p50"] == pytest.approx(1.1)  # of the runs that reached
    assert f["stop_reasons"] == {"arrived": 2, "stalled": 1}
    assert by[(0.05, "none")]["runs"] == 1
    assert by[(0.1, "rotating")]["stop_reasons"] == {"error": 1}


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory: pytest.TempPathFactory) -> dict[int, Path]:
    """The same tiny sweep (1 density x 2 seeds x 2 methods) in 2 processes and in 1."""
    src = small_mission(tmp_path_factory.mktemp("mission"))
    out = {}
    for jobs in (2, 1):
        d = tmp_path_factory.mktemp(f"jobs{jobs}")
        extra = [] if jobs == 2 else ["--no-plots"]
        done = iapf(str(src), "--density", "0.01", "--seeds", "2", "--jobs", str(jobs),
                    "--out", str(d), *extra)  # fmt: skip
        assert done.returncode == 0, done.stderr
        assert "runs in" in done.stdout and "success" in done.stdout
        out[jobs] = d
    return out


def _rows(folder: Path) -> list[dict[str, str]]:
    with (folder / "sweep.csv").open(encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def test_sweep_writes_one_row_per_run_and_the_family_table(sweeps: dict[int, Path]) -> None:
    rows = _rows(sweeps[2])
    assert len(rows) == 4 and list(rows[0]) == list(ROW_KEYS)
    assert {(r["seed"], r["escape"]) for r in rows} == {
        (s, e) for s in ("1", "2") for e in ("none", "rotating")
    }
    assert all(r["error"] == "" and int(r["n_obstacles"]) > 1 for r in rows)
    meta = json.loads((sweeps[2] / "sweep.json").read_text())
    assert meta["jobs"] == 2 and len(meta["runs"]) == 4
    fam = {f["escape"]: f for f in meta["families"]}
    for esc, f in fam.items():
        mine = [r for r in rows if r["escape"] == esc]
        assert f["runs"] == len(mine) == 2
        assert f["success"] == sum(r["success"] == "True" for r in mine)
    assert (sweeps[2] / "sweep.png").stat().st_size > 0


def test_the_rows_do_not_depend_on_the_number_of_processes(sweeps: dict[int, Path]) -> None:
    def key(r: dict[str, str]) -> dict[str, str]:
        return {k: v for k, v in r.items() if k != "wall_time_s"}

    assert [key(r) for r in _rows(sweeps[2])] == [key(r) for r in _rows(sweeps[1])]
    assert not (sweeps[1] / "sweep.png").exists()


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["--density", "0.9"], "--density"),
        (["--seeds", "0"], "--seeds"),
        (["--radius-range", "5", "2"], "--radius-range"),
        (["--jobs", "0"], "--jobs"),
    ],
)
def test_bad_options_exit_2_with_one_line(tmp_path: Path, args: list[str], says: str) -> None:
    done = iapf(str(small_mission(tmp_path)), *args, "--out", str(tmp_path / "o"))
    assert done.returncode == 2
    assert says in done.stderr and len(done.stderr.strip().splitlines()) == 1


def test_a_bad_mission_file_exits_2_naming_it(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("schema_version: 1\nname: x\n")
    done = iapf(str(bad), "--out", str(tmp_path / "o"))
    assert done.returncode == 2 and str(bad) in done.stderr
