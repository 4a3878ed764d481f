"""trajectory.npz round-trips with names, shapes and metadata; the tidy table is consistent."""

from __future__ import annotations

import csv
import json
from dataclasses import fields, replace
from pathlib import Path

import numpy as np

from companion.report.datafile import (
    ARRAYS,
    load_trajectory,
    save_csv,
    save_trajectory,
    tidy_columns,
)
from companion.report.trajectory import Trajectory
from tests.report.synthetic import detour_swarm


def test_npz_round_trip_keeps_names_shapes_and_metadata(tmp_path: Path) -> None:
    tr = replace(detour_swarm(40), exact_min_clearance_m=1.25)
    path = tmp_path / "trajectory.npz"
    save_trajectory(path, tr, metadata={"mission": "unit", "target_m": [200.0, 0.0, 20.0]})

    back, meta = load_trajectory(path)
    for f in fields(Trajectory):
        a, b = getattr(tr, f.name), getattr(back, f.name)
        if isinstance(a, np.ndarray):
            assert a.shape == b.shape, f.name
            assert a.dtype == b.dtype, f.name
            np.testing.assert_array_equal(a, b, err_msg=f.name)
        else:
            assert a == b, f.name
    assert meta["mission"] == "unit"
    assert meta["vehicle_ids"] == ["L", "F1", "F2", "F3", "F4", "F5"]
    assert meta["leader_id"] == "L"
    assert "ENU" in meta["frame"]
    assert meta["arrays"]["q_m"]["unit"] == "m"
    assert meta["arrays"]["v_m_s"]["unit"] == "m/s"

    # plain numpy, no pickle: every documented array is there under its own name
    with np.load(path, allow_pickle=False) as raw:
        assert set(ARRAYS) <= set(raw.files)
        assert raw["q_m"].shape == (40, 6, 3)
        assert raw["vehicle_ids"].tolist() == list(tr.vehicle_ids)
        assert json.loads(str(raw["metadata"]))["format"] == "iapf-trajectory"


def test_tidy_columns_have_one_row_per_sample_and_vehicle(tmp_path: Path) -> None:
    tr = detour_swarm(10)
    cols = tidy_columns(tr)
    lengths = {name: len(col) for name, col in cols.items()}
    assert set(lengths.values()) == {10 * 6}
    # row k is sample k // 6 of vehicle k % 6
    k = 6 * 7 + 4
    assert cols["vehicle"][k] == "F4"
    assert cols["t_s"][k] == tr.t_s[7]
    assert cols["y_m"][k] == tr.q_m[7, 4, 1]
    assert cols["vz_m_s"][k] == tr.v_m_s[7, 4, 2]
    assert cols["is_leader"][6 * 3] and not cols["is_leader"][6 * 3 + 1]

    path = tmp_path / "trajectory.csv"
    assert save_csv(path, tr)
    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 60
    assert list(rows[0]) == list(cols)
    assert rows[k]["vehicle"] == "F4"
    assert float(rows[k]["x_m"]) == float(f"{tr.q_m[7, 4, 0]:.6g}")
    assert rows[0]["tracking_error_m"] == ""  # the leader's NaN
