"""Mission files as hostile input: the attack files of issue 9 get one clear line and exit 2,
and 10,000 generated files (random text, random YAML documents, valid missions with one field
replaced by anything) are each answered by a Mission or a MissionError, never a traceback."""

from __future__ import annotations

import argparse
import contextlib
import copy
import io
import math
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.cli import check, main
from companion.mission.yamlread import MAX_DEPTH, MAX_FILE_BYTES
from tests.core.helpers import mission_dict

# ---------------------------------------------------------------- the attack files of issue 9


def _alias_bomb() -> str:
    """1.8 KB that PyYAML expands 9x per level ("billion laughs")."""
    lines = ['a0: &a0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for i in range(1, 10):
        lines.append(f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]")
    return "\n".join(lines) + "\n"


def _mission(edit: Callable[[dict[str, Any]], Any]) -> str:
    d = mission_dict()
    edit(d)
    return yaml.safe_dump(d)


def _random(**over: Any) -> dict[str, Any]:
    spec: dict[str, Any] = {
        "count": 10,
        "region_min_m": [0, -50, 10],
        "region_max_m": [100, 50, 50],
        "radius_range_m": [1.0, 2.0],
        "seed": 1,
    }
    spec.update(over)
    return spec


ATTACKS: list[tuple[str, Callable[[], str], str]] = [
    ("alias bomb", _alias_bomb, "line 2, column 10: YAML aliases (*a0) are not allowed"),
    (
        "deep flow nesting",
        lambda: "a: " + "[" * 10_000 + "]" * 10_000 + "\n",
        f"expected at most {MAX_DEPTH} levels of nesting",
    ),
    (
        "deep block nesting",
        lambda: "".join(" " * i + "a:\n" for i in range(1000)),
        f"expected at most {MAX_DEPTH} levels of nesting",
    ),
    ("100 KB of [", lambda: "[" * 100_000, f"expected at most {MAX_DEPTH} levels of nesting"),
    (
        "bearing .inf",
        lambda: _mission(lambda d: d["formation"]["slots"][0].update(bearing_deg=math.inf)),
        "formation.slots[0].bearing_deg: expected a finite number (got inf)",
    ),
    (
        "NaN target",
        lambda: _mission(lambda d: d.update(target_m=[math.nan, 0.0, 30.0])),
        "target_m[0]: expected a finite number (got nan)",
    ),
    (
        "infinite speed",
        lambda: _mission(lambda d: d.update(limits={"v_max_m_s": math.inf})),
        "limits.v_max_m_s: expected a finite number (got inf)",
    ),
    (
        "tiny time step",
        lambda: _mission(lambda d: d.update(sim={"dt_s": 1e-300})),
        "sim.dt_s: expected greater than or equal to 0.0001 (got 1e-300)",
    ),
    (
        "huge time step",
        lambda: _mission(lambda d: d.update(sim={"dt_s": 1e300})),
        "sim.dt_s: expected less than or equal to 1",
    ),
    (
        "random count 1e9",
        lambda: _mission(lambda d: d["obstacles"].update(random=_random(count=10**9))),
        "obstacles.random.count: expected less than or equal to 500 (got 1000000000)",
    ),
    (
        "max_tries 1e9",
        lambda: _mission(lambda d: d["obstacles"].update(random=_random(max_tries=10**9))),
        "obstacles.random.max_tries: expected less than or equal to 20000 (got 1000000000)",
    ),
    (
        "65 vehicles",
        lambda: _mission(
            lambda d: d.update(
                vehicles=[{"id": f"v{i}", "start_m": [2.0 * i, 0.0, 30.0]} for i in range(65)]
            )
        ),
        "vehicles: expected at most 64 items",
    ),
    (
        "far away start",
        lambda: _mission(lambda d: d["vehicles"][0].update(start_m=[1e300, 0.0, 30.0])),
        "vehicles[0].start_m[0]: expected less than or equal to 100000",
    ),
    (
        "duplicate key",
        lambda: _mission(lambda d: None) + "leader: F1\n",
        "duplicate key 'leader' (expected each key once per mapping)",
    ),
    (
        "huge integer",
        lambda: _mission(lambda d: None).replace(
            "schema_version: 1", "schema_version: 1" + "0" * 5000
        ),
        "integer with 5001 digits (expected at most 100)",
    ),
    (
        "python tag",
        lambda: "name: !!python/object/apply:os.system ['true']\n",
        "YAML syntax error: could not determine a constructor",
    ),
    ("bad timestamp", lambda: "name: 2020-13-45\n", "bad YAML value: month must be in 1..12"),
]


@pytest.mark.parametrize(("what", "text", "line"), ATTACKS, ids=[a[0] for a in ATTACKS])
def test_attack_file_gets_one_line_and_exit_2(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    what: str,
    text: Callable[[], str],
    line: str,
) -> None:
    f = tmp_path / "attack.yaml"
    f.write_text(text())
    assert main(["check", str(f)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(f"{f}: ")
    assert line in err[0], err[0]


def test_a_37_mb_file_is_refused_unread(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "big.yaml"
    with f.open("wb") as out:  # sparse: the size is what matters, not the bytes
        out.truncate(37 * 1024 * 1024)
    assert main(["check", str(f)]) == 2
    assert capsys.readouterr().err.strip() == (
        f"{f}: file larger than {MAX_FILE_BYTES // 1024} KiB (expected a mission file)"
    )


def test_a_huge_bad_value_is_shortened_before_it_is_shown(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "m.yaml"
    f.write_text(_mission(lambda d: d.update(target_m="y" * 500_000)))
    assert main(["check", str(f)]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith(f"{f}: target_m: expected a list (got 'yyyyyy")
    assert len(line) < len(str(f)) + 120


def test_a_hostile_key_is_quoted_and_shortened(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "m.yaml"
    f.write_text(_mission(lambda d: d.update({"evil\nkey " + "k" * 5000: 1})))
    assert main(["check", str(f)]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith(f"{f}: 'evil\\nkey kkkk")
    assert "unknown field" in line
    assert len(line) < len(str(f)) + 400


def test_thousands_of_problems_are_reported_as_twenty_and_a_count(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "m.yaml"
    f.write_text(
        _mission(
            lambda d: d["obstacles"].update(
                balls=[{"center_m": [0, 0, "high"], "radius_m": -1} for _ in range(400)]
            )
        )
    )
    assert main(["check", str(f)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 21
    assert err[-1] == f"{f}: ... and 780 more problems"


def test_the_cli_process_answers_an_alias_bomb_without_traceback(tmp_path: Path) -> None:
    f = tmp_path / "bomb.yaml"
    f.write_text(_alias_bomb())
    r = subprocess.run(
        [sys.executable, "-m", "companion", "check", str(f)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert r.stderr.count("\n") == 1


# ---------------------------------------------------------------- 10,000 generated inputs


def _examples(n: int) -> int:
    """n, or n scaled by IAPF_FUZZ_SCALE (e.g. 0.1 while editing; the default is the full 10,000)."""
    return max(10, round(n * float(os.environ.get("IAPF_FUZZ_SCALE", "1"))))


_SETTINGS = {
    "deadline": None,  # no wall clock in tests: the attack files above pin the slow cases
    "derandomize": True,
    "database": None,
    "suppress_health_check": [HealthCheck.too_slow, HealthCheck.data_too_large],
}


def _answer(path: Path) -> None:
    """Load the file as `iapf check` does: exit 0 with an ok line, or 2 with one-line problems.

    (check.run directly: building the whole argparse tree per example would cost more than
    loading the file.)
    """
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        status = check.run(argparse.Namespace(files=[path]))
    lines = err.getvalue().splitlines()
    if status == 0:
        assert out.getvalue().startswith(f"{path}: ok (") and not lines
        return
    assert status == 2
    assert 1 <= len(lines) <= 21
    for line in lines:
        assert line.startswith(f"{path}: ")
        assert len(line) < len(str(path)) + 400, line


def _scratch(factory: pytest.TempPathFactory) -> Path:
    """One file per test, rewritten by every example (a directory each would cost more)."""
    return factory.getbasetemp() / "fuzz.yaml"


_YAMLISH = st.text(
    alphabet=st.sampled_from(list("[]{}:,-&*!|>'\"#\n ?%@.0123456789eabc\t")), max_size=300
)


@pytest.mark.timeout(900)  # 3000 + 3000 + 4000 = 10,000 files; minutes on a loaded machine
@settings(max_examples=_examples(3000), **_SETTINGS)
@given(text=st.one_of(_YAMLISH, st.text(max_size=300), st.binary(max_size=300)))
def test_random_text_is_answered(
    tmp_path_factory: pytest.TempPathFactory, text: str | bytes
) -> None:
    f = _scratch(tmp_path_factory)
    if isinstance(text, bytes):
        f.write_bytes(text)
    else:
        f.write_text(text, encoding="utf-8", errors="surrogatepass")
    _answer(f)


_SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(),
    st.floats(),
    st.text(max_size=12),
    st.sampled_from([0, 1, -1, 1e-300, 1e300, 10**9, "1", "nan", ".inf", "L", "F1"]),
)
_VALUES = st.recursive(
    _SCALARS,
    lambda inner: (
        st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=10), inner, max_size=5)
    ),
    max_leaves=10,
)


@pytest.mark.timeout(900)
@settings(max_examples=_examples(3000), **_SETTINGS)
@given(doc=_VALUES)
def test_random_yaml_documents_are_answered(
    tmp_path_factory: pytest.TempPathFactory, doc: Any
) -> None:
    f = _scratch(tmp_path_factory)
    f.write_text(_dump(doc))
    _answer(f)


def _dump(doc: Any) -> str:
    return str(yaml.dump(doc, Dumper=yaml.CSafeDumper))


def _paths(node: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix] if prefix else []
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _paths(v, (*prefix, i))
    return out


_BASE = mission_dict(
    obstacles={"balls": [{"center_m": [50.0, 0.0, 30.0], "radius_m": 8.0}], "random": _random()},
    limits={"v_max_m_s": 5.0, "geofence": {"min_m": [-100, -100, 1], "max_m": [200, 100, 90]}},
    sim={"dt_s": 0.01, "t_max_s": 100.0},
    graph={"kind": "complete"},
    escape={"method": "rotating"},
)
_BASE_PATHS = _paths(_BASE)


@pytest.mark.timeout(900)
@settings(max_examples=_examples(4000), **_SETTINGS)
@given(where=st.lists(st.sampled_from(_BASE_PATHS), min_size=1, max_size=3), data=st.data())
def test_a_valid_mission_with_fields_replaced_by_anything_is_answered(
    tmp_path_factory: pytest.TempPathFactory, where: list[tuple[Any, ...]], data: st.DataObject
) -> None:
    doc = copy.deepcopy(_BASE)
    for path in where:
        node = doc
        try:
            for part in path[:-1]:
                node = node[part]
            node[path[-1]] = data.draw(_VALUES)
        except (KeyError, IndexError, TypeError):  # an earlier replacement removed the path
            continue
    f = _scratch(tmp_path_factory)
    f.write_text(_dump(doc))
    _answer(f)
