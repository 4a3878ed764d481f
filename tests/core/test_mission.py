"""Mission files: every file in missions/ loads; broken files get one clear line per problem
and exit 2 from `iapf check`; the random generator is deterministic; slots are the lattice."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from companion.cli import main
from companion.core import control_params
from companion.errors import MissionError
from companion.mission import load_mission, parse_mission
from tests.core.helpers import mission_dict

MISSIONS = Path(__file__).resolve().parents[2] / "missions"


@pytest.mark.parametrize("path", sorted(MISSIONS.glob("*.yaml")), ids=lambda p: p.name)
def test_every_mission_file_loads(path: Path) -> None:
    m = load_mission(path)
    assert m.name == path.stem
    assert m.leader in m.vehicle_ids
    with pytest.raises(Exception, match="frozen"):
        m.name = "x"  # type: ignore[misc]


def test_check_ok_lists_vehicles_and_obstacles(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check", str(MISSIONS / "paper_random.yaml")]) == 0
    assert (
        capsys.readouterr().out.strip().endswith("paper_random.yaml: ok (6 vehicles, 24 obstacles)")
    )


def _check(tmp_path: Path, capsys: pytest.CaptureFixture[str], data: Any) -> list[str]:
    f = tmp_path / "m.yaml"
    f.write_text(data if isinstance(data, str) else yaml.safe_dump(data))
    assert main(["check", str(f)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err and all(line.startswith(f"{f}: ") for line in err)
    return [line[len(f"{f}: ") :] for line in err]


def _broken(edit: Any) -> dict[str, Any]:
    d = mission_dict()
    edit(d)
    return d


CASES: list[tuple[str, Any, str]] = [
    (
        "wrong type",
        lambda d: d["vehicles"][0].update(start_m=[0, 0, "high"]),
        "vehicles[0].start_m[2]: expected a valid number (got 'high')",
    ),
    (
        "string number",
        lambda d: d["gains"].update(k_t="1") if "gains" in d else d.update(gains={"k_t": "1"}),
        "gains.k_t: expected a valid number (got '1')",
    ),
    ("missing field", lambda d: d.pop("target_m"), "target_m: required field is missing"),
    (
        "missing nested",
        lambda d: d["origin"].pop("alt_m"),
        "origin.alt_m: required field is missing",
    ),
    (
        "unknown key",
        lambda d: d["vehicles"][1].update(colour="red"),
        "vehicles[1].colour: unknown field (expected one of: id, start_m)",
    ),
    (
        "unknown top key",
        lambda d: d.update(speed=3),
        "speed: unknown field (expected one of: schema_version, name",
    ),
    (
        "negative radius",
        lambda d: d["obstacles"]["balls"][0].update(radius_m=-2.0),
        "obstacles.balls[0].radius_m: expected greater than 0 (got -2.0)",
    ),
    (
        "start inside obstacle",
        lambda d: d["vehicles"][2].update(start_m=[50.0, 1.0, 30.0]),
        "vehicles[2].start_m: expected a start outside every obstacle (inside obstacles.balls[0])",
    ),
    (
        "no such leader",
        lambda d: d.update(leader="Q"),
        "leader: expected the id of one of the vehicles ['L', 'F1', 'F2'] (got 'Q')",
    ),
    (
        "duplicate id",
        lambda d: d["vehicles"][2].update(id="F1"),
        "vehicles[2].id: expected a unique id (got duplicate 'F1')",
    ),
    (
        "slot for leader",
        lambda d: d["formation"]["slots"][0].update(vehicle="L"),
        "formation.slots[0].vehicle: expected a follower, the leader has no slot (got 'L')",
    ),
    (
        "follower without slot",
        lambda d: d["formation"]["slots"].pop(),
        "formation.slots: expected a slot for follower 'F2' (none given)",
    ),
    (
        "bad method",
        lambda d: d.update(escape={"method": "spin"}),
        "escape.method: expected 'none' or 'rotating'",
    ),
    (
        "edge to nobody",
        lambda d: d.update(
            graph={"kind": "explicit", "edges": [["L", "F1"], ["L", "F2"], ["F1", "Z"]]}
        ),
        "graph.edges[2][1]: expected a vehicle id (got 'Z')",
    ),
    (
        "follower off leader",
        lambda d: d.update(graph={"kind": "explicit", "edges": [["L", "F1"], ["F1", "F2"]]}),
        "graph.edges: expected follower 'F2' to be adjacent to the leader 'L' (no edge)",
    ),
    (
        "target outside fence",
        lambda d: d.update(limits={"geofence": {"min_m": [-50, -50, 1], "max_m": [90, 50, 60]}}),
        "target_m: expected a target inside limits.geofence (got [100.0, 0.0, 30.0])",
    ),
    (
        "underground start",
        lambda d: d["vehicles"][0].update(start_m=[0.0, 0.0, 0.0]),
        "vehicles[0].start_m: expected a start altitude z > 0 [m] (got 0.0)",
    ),
    (
        "slot both forms",
        lambda d: d["formation"]["slots"][0].update(offset_m=[-5, 0, 0]),
        "formation.slots[0]: give either offset_m or distance_m + bearing_deg, not both",
    ),
    (
        "stray heading",
        lambda d: d["formation"].update(heading_deg=10.0),
        "formation.heading_deg: only used with heading: fixed",
    ),
    (
        "coinciding slots",
        lambda d: d["formation"]["slots"][1].update(bearing_deg=30.0),
        "formation.slots[1]: expected slots at least limits.min_separation_m = 2.0 m apart "
        "(F1 and F2 are 0.00 m apart)",
    ),
    (
        "slot on the leader",
        lambda d: d["formation"]["slots"][0].update(distance_m=1.0),
        "formation.slots[0]: expected slots at least limits.min_separation_m = 2.0 m apart "
        "(L and F1 are 1.00 m apart)",
    ),
    (
        "underground target",
        lambda d: d.update(target_m=[100.0, 0.0, -1.0]),
        "target_m: expected a target altitude z > 0 [m] (got -1.0)",
    ),
    (
        "vehicles not a list",
        lambda d: d.update(vehicles=3),
        "vehicles: expected a list (got 3)",
    ),
    (
        "bad name",
        lambda d: d.update(name="my mission"),
        "name: expected a string matching '^[A-Za-z0-9_-]+$' (got 'my mission')",
    ),
]


@pytest.mark.parametrize(("what", "edit", "line"), CASES, ids=[c[0] for c in CASES])
def test_check_broken_file_names_field_and_expectation(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], what: str, edit: Any, line: str
) -> None:
    problems = _check(tmp_path, capsys, _broken(edit))
    assert any(p.startswith(line) for p in problems), problems


def test_check_reports_every_problem_at_once(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    def edit(d: dict[str, Any]) -> None:
        d["vehicles"][0]["start_m"] = [0, 0, "x"]
        d["obstacles"]["balls"][0]["radius_m"] = 0
        d["extra"] = 1

    assert len(_check(tmp_path, capsys, _broken(edit))) == 3


@pytest.mark.parametrize(
    ("text", "line"),
    [
        ("a: [1, 2\nb: 3\n", "line 2, column 2: YAML syntax error: expected ',' or ']'"),
        ("- 1\n- 2\n", "expected a mapping of mission fields at the top level (got list)"),
        ("", "expected a mapping of mission fields at the top level (got an empty file)"),
    ],
)
def test_check_not_yaml_or_not_a_mapping(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, line: str
) -> None:
    assert _check(tmp_path, capsys, text)[0].startswith(line)


def test_check_missing_file_and_many_files(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = tmp_path / "nope.yaml"
    assert main(["check", str(MISSIONS / "demo.yaml"), str(missing)]) == 2
    cap = capsys.readouterr()
    assert "demo.yaml: ok (3 vehicles, 1 obstacles)" in cap.out
    assert cap.err.strip() == f"{missing}: file not found (expected a readable mission YAML file)"


def test_check_cli_process_prints_no_traceback(tmp_path: Path) -> None:
    f = tmp_path / "bad.yaml"
    f.write_text("schema_version: 1\nname: [1, 2\n")
    out = subprocess.run(
        [sys.executable, "-m", "companion", "check", str(f)], capture_output=True, text=True
    )
    assert out.returncode == 2
    assert "Traceback" not in out.stderr and out.stderr.startswith(f"{f}: line ")


def test_random_obstacles_are_deterministic_and_keep_their_gap() -> None:
    rnd = {
        "count": 30,
        "region_min_m": [10.0, -30.0, 10.0],
        "region_max_m": [90.0, 30.0, 50.0],
        "radius_range_m": [2.0, 5.0],
        "seed": 3,
        "min_gap_m": 6.0,
        "min_spacing_m": 1.0,
    }
    a = parse_mission(mission_dict(obstacles={"random": rnd}))
    b = parse_mission(mission_dict(obstacles={"random": rnd}))
    c = parse_mission(mission_dict(obstacles={"random": dict(rnd, seed=4)}))
    assert a.balls == b.balls and a.balls != c.balls and len(a.balls) == 30
    keep = [v.start_m for v in a.vehicles] + [a.target_m]
    centres = np.array([x.center_m for x in a.balls])
    radii = np.array([x.radius_m for x in a.balls])
    for p in keep:
        assert np.all(np.linalg.norm(centres - p, axis=1) - radii >= 6.0)
    gaps = np.linalg.norm(centres[:, None] - centres[None], axis=2) - radii[:, None] - radii[None]
    np.fill_diagonal(gaps, np.inf)
    assert gaps.min() >= 1.0
    assert np.all((centres >= [10, -30, 10]) & (centres <= [90, 30, 50]))


def test_random_obstacles_impossible_request_is_a_mission_error() -> None:
    rnd = {
        "count": 50,
        "region_min_m": [40.0, -2.0, 28.0],
        "region_max_m": [44.0, 2.0, 32.0],
        "radius_range_m": [3.0, 4.0],
        "seed": 1,
        "min_spacing_m": 2.0,
        "max_tries": 500,
    }
    with pytest.raises(MissionError) as exc:
        parse_mission(mission_dict(obstacles={"random": rnd}), source="x.yaml")
    assert exc.value.problems[0].startswith("obstacles.random: placed only ")


def test_paper_slots_form_a_triangular_lattice() -> None:
    p = control_params(load_mission(MISSIONS / "paper_local_minimum.yaml"))
    off = p.offsets_m  # heading +x: formation frame == ENU
    np.testing.assert_allclose(
        off,
        [
            [0, 0, 0],
            [-8.660254, -5, 0],
            [-8.660254, 5, 0],
            [-17.320508, -10, 0],
            [-17.320508, 0, 0],
            [-17.320508, 10, 0],
        ],
        atol=1e-6,
    )
    d = p.d_des_m
    for i, j in ((0, 1), (0, 2), (1, 2), (1, 3), (1, 4), (2, 4), (2, 5), (3, 4), (4, 5)):
        assert d[i, j] == pytest.approx(10.0, abs=1e-5)


def test_fixed_heading_and_elevation_rotate_slots() -> None:
    m = parse_mission(
        mission_dict(
            formation={
                "heading": "fixed",
                "heading_deg": 90.0,
                "slots": [
                    {
                        "vehicle": "F1",
                        "distance_m": 10.0,
                        "bearing_deg": 0.0,
                        "elevation_deg": 30.0,
                    },
                    {"vehicle": "F2", "offset_m": [0.0, 6.0, 0.0]},
                ],
            }
        )
    )
    off = control_params(m).offsets_m
    np.testing.assert_allclose(
        off[1], [0.0, -10 * np.cos(np.pi / 6), -5.0], atol=1e-9
    )  # behind = south, below
    np.testing.assert_allclose(off[2], [-6.0, 0.0, 0.0], atol=1e-9)  # left of north-facing = west


def test_gnron_defaults_on_and_can_be_turned_off() -> None:
    on = parse_mission(mission_dict())
    off = parse_mission(mission_dict(gains={"gnron": None}))
    assert on.gains.gnron is not None and on.gains.gnron.n == 2.0
    assert off.gains.gnron is None
    assert control_params(off).gnron_n == 0.0


def test_with_escape_keeps_generated_obstacles() -> None:
    m = load_mission(MISSIONS / "paper_random.yaml")
    n = m.with_escape("none")
    assert n.escape.method == "none" and m.escape.method == "rotating"
    assert n.balls == m.balls and len(n.balls) == 24


def test_problems_carry_the_yaml_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    text = (MISSIONS / "demo.yaml").read_text()
    text = text.replace(
        "{id: F2, start_m: [-6.928203, 4.0, 15.0]}", "{id: F2, start_m: [-6.9, 4.0, low]}"
    )
    text = text.replace("on_arrival: hold", "on_arrival: hold\nspeed_m_s: 3")
    lines = _check(tmp_path, capsys, text)
    f2 = next(i for i, t in enumerate(text.splitlines(), 1) if "id: F2" in t)
    extra = next(i for i, t in enumerate(text.splitlines(), 1) if t.startswith("speed_m_s"))
    assert f"vehicles[2].start_m[2]: expected a valid number (got 'low') (line {f2})" in lines
    assert any(
        p.startswith("speed_m_s: unknown field") and p.endswith(f"(line {extra})") for p in lines
    )
