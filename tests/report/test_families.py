"""The planner's scenario families: every scenario is a valid mission with the base mission's
settings, the generated lattice is a triangular lattice, and `iapf sweep --family` flies a
family with a file's settings, one row per scenario and method."""

from __future__ import annotations

import csv
import itertools
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from companion.mission import parse_mission
from companion.report.families import FAMILIES, _lattice_n, mission_doc, scenarios
from companion.report.sweep import apply_overrides, family_jobs
from tests.report.test_sweep import iapf, small_mission

REPO = Path(__file__).resolve().parents[2]
PAPER = yaml.safe_load((REPO / "missions" / "paper_local_minimum.yaml").read_text())


@pytest.mark.parametrize("family", list(FAMILIES))
def test_every_scenario_is_a_mission_with_the_base_settings(family: str) -> None:
    base = apply_overrides(PAPER, ["escape.guide=true", "gains.p_o_m=14"])
    names = set()
    for sc in FAMILIES[family]():
        m = parse_mission(mission_doc(sc, base), source=sc.name)
        names.add(sc.name)
        assert m.gains.p_o_m == 14.0 and m.escape.guide.enabled
        assert m.limits.geofence is None  # the families fly outside the paper's box
        assert m.target_m == sc.target_m and m.leader == "L"
    assert len(names) == len(list(FAMILIES[family]()))  # names are unique in a family


def test_the_generated_lattice_is_triangular_and_fills_rows_from_the_middle() -> None:
    slots = _lattice_n(19)
    off = np.array([s["offset_m"] for s in slots])
    assert len({s["vehicle"] for s in slots}) == 19 and off.shape == (19, 3)
    gaps = [float(np.linalg.norm(a - b)) for a, b in itertools.combinations(off, 2)]
    assert min(gaps) == pytest.approx(10.0, abs=1e-3)  # side 10, no two slots closer
    rows = np.unique(off[:, 0])
    assert len(rows) == 5 and (off[:, 0] < 0).all()  # 2 + 3 + 4 + 5, then 5 of row 5's 6
    last = off[off[:, 0] == rows.min()]
    assert len(last) == 5 and abs(float(last[:, 1].mean())) <= 5.0 + 1e-9  # one side short


def test_family_jobs_take_the_files_settings_and_each_method(tmp_path: Path) -> None:
    doc = yaml.safe_load(small_mission(tmp_path).read_text())
    todo = family_jobs(doc, ["goal_near"], ["none", "rotating"], "small.yaml")
    n = len(list(FAMILIES["goal_near"]()))
    assert len(todo) == 2 * n and {j.escape for j in todo} == {"none", "rotating"}
    job = todo[0]
    assert (job.density, job.group) == (None, "goal_near")
    assert job.what == f"family goal_near, scenario {job.scenario}"
    assert job.doc.get("gains") == doc.get("gains") and job.doc["escape"] == doc["escape"]


def test_overrides_set_nested_fields_and_name_a_path_through_a_value() -> None:
    doc = apply_overrides({"escape": "rotating", "gains": {"k_t": 1.0}}, ["gains.k_t=2", "a.b=3"])
    assert doc["gains"]["k_t"] == 2 and doc["a"] == {"b": 3}
    with pytest.raises(ValueError, match="escape.guide=true: escape is not a mapping"):
        apply_overrides({"escape": "rotating"}, ["escape.guide=true"])


def test_sweep_flies_a_family_with_the_files_settings(tmp_path: Path) -> None:
    out = tmp_path / "o"
    done = iapf(str(small_mission(tmp_path)), "--family", "goal_near", "--escape", "rotating",
                "--set", "escape.guide=true", "--jobs", "2", "--out", str(out), "--no-plots")  # fmt: skip
    assert done.returncode == 0, done.stderr
    with (out / "sweep.csv").open(encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    names = [sc.name for sc in scenarios(["goal_near"])]
    assert [r["scenario"] for r in rows] == names  # no random field without --density
    assert {(r["family"], r["escape"], r["density"], r["seed"]) for r in rows} == {
        ("goal_near", "rotating", "", "")
    }
    assert all(r["error"] == "" and r["success"] == "True" for r in rows)
    meta = json.loads((out / "sweep.json").read_text())
    assert meta["scenario_families"] == ["goal_near"] and meta["overrides"] == ["escape.guide=true"]
    (fam,) = meta["families"]
    assert (fam["family"], fam["runs"], fam["success"]) == ("goal_near", len(names), len(names))
    assert "goal_near" in done.stdout


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["--set", "nokey"], "--set nokey: expected KEY=YAML"),
        (["--set", "escape.method=fly"], "[family goal_near, scenario behind_r10_gap2]"),
        (["--family", "nonsense"], "--family nonsense: expected one of collinear, concave"),
    ],
)
def test_a_bad_family_option_exits_2_with_one_line(
    tmp_path: Path, args: list[str], says: str
) -> None:
    done = iapf(str(small_mission(tmp_path)), "--family", "goal_near", *args,
                "--out", str(tmp_path / "o"))  # fmt: skip
    assert done.returncode == 2, done.stderr
    assert says in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1, done.stderr


def test_no_family_asked_is_no_family_run(tmp_path: Path) -> None:
    doc = yaml.safe_load(small_mission(tmp_path).read_text())
    assert family_jobs(doc, [], ["rotating"], "small.yaml") == []
    assert scenarios([]) == [] and len(scenarios()) == sum(
        len(list(g())) for g in FAMILIES.values()
    )


def test_sweep_wind_and_drift_options_reach_every_run(tmp_path: Path) -> None:
    src = str(small_mission(tmp_path))
    common = ("--density", "0.01", "--seeds", "1", "--escape", "rotating", "--no-plots")
    calm = iapf(src, *common, "--out", str(tmp_path / "calm"))
    gusty = iapf(src, *common, "--wind-m-s", "6", "--gust-m-s", "2", "--pos-drift-m", "0.5",
                 "--out", str(tmp_path / "gusty"))  # fmt: skip
    assert calm.returncode == 0 and gusty.returncode == 0, calm.stderr + gusty.stderr
    meta = json.loads((tmp_path / "gusty" / "sweep.json").read_text())
    assert meta["overrides"] == [
        "sim.faults.wind_m_s=6.0",
        "sim.faults.gust_m_s=2.0",
        "sim.faults.pos_drift_m=0.5",
    ]
    (a,) = json.loads((tmp_path / "calm" / "sweep.json").read_text())["runs"]
    (b,) = meta["runs"]
    assert b["error"] is None and b["collisions"] == 0
    assert a["max_tracking_error_m"] != b["max_tracking_error_m"]  # the gusts moved them
