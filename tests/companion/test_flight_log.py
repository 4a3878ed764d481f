"""The flight log goes to disk as the flight goes: parts every half second, merged at exit."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from companion.fly.control import Setpoint
from companion.fly.log import PART_GLOB, SAMPLES, VehicleLog, has_samples, load_samples

Z = np.zeros(3)


def setpoint(k: int) -> Setpoint:
    v = np.array([float(k), 0.0, 0.0])
    return Setpoint(
        vel_m_s=v, acc_m_s2=Z, u_m_s2=Z, f_attract=Z, f_repulse=Z, f_formation=Z,
        f_escape=Z, escape_active=k % 2 == 1, escape_axis=None, goal_m=Z,
        tracking_error_m=0.1 * k, clearance_m=5.0, resynced=False, q_ref_m=Z, v_ref_m_s=Z,
    )  # fmt: skip


class FakeWall:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def fly(vlog: VehicleLog, n: int, *, t0: float = 100.0, dt: float = 0.04) -> None:
    for k in range(n):
        phase = "assemble" if k < n // 2 else "go"
        vlog.sample(t0 + k * dt, phase, np.array([k, 0.0, 10.0]), Z, setpoint(k), 1.0, 3)


def test_samples_reach_the_disk_every_half_second_and_leave_memory(tmp_path: Path) -> None:
    wall = FakeWall()
    with VehicleLog(tmp_path, "F1", wall=wall) as vlog:
        fly(vlog, 100)  # 4 s of vehicle time at 25 Hz, no wall time: parts by vehicle time
        parts = sorted(tmp_path.glob(PART_GLOB))
        assert len(parts) == 7  # every 0.5 s (13 samples each: >= 0.5 s apart)
        assert len(vlog._rows["t_s"]) < 13  # what is not on disk yet, bounded
        on_disk = load_samples(tmp_path)  # what a SIGKILL would leave
        assert on_disk is not None
        assert on_disk["t_s"][-1] >= 100.0 + 99 * 0.04 - 0.5
        assert not (tmp_path / SAMPLES).exists()
    # a clean exit: one samples.npz with every sample, in order, and no parts
    assert not list(tmp_path.glob(PART_GLOB))
    s = load_samples(tmp_path)
    assert s is not None and s["t_s"].size == 100
    assert np.allclose(np.diff(s["t_s"]), 0.04)
    assert [str(x) for x in s["phase_names"]] == ["assemble", "go"]
    assert (s["phase"] == 0).sum() == 50 and (s["phase"] == 1).sum() == 50
    assert s["q_m"].shape == (100, 3) and s["q_m"][-1, 0] == 99
    assert s["escape_active"].sum() == 50


def test_parts_give_back_the_arrays_a_merge_writes(tmp_path: Path) -> None:
    """Parts are one packed float table (cheap to write in flight); read back they are the
    arrays samples.npz holds, dtypes and NaN included."""
    wall = FakeWall()
    with VehicleLog(tmp_path / "a", "F1", wall=wall) as vlog:
        fly(vlog, 40)
        vlog.sample(200.0, "go", np.array([np.nan, 0.0, 1.0]), Z, setpoint(1), 2.5, 4)
        vlog.write_part()
        from_parts = load_samples(tmp_path / "a")
    merged = load_samples(tmp_path / "a")
    assert from_parts is not None and merged is not None
    assert sorted(from_parts) == sorted(merged)
    for k, v in merged.items():
        assert from_parts[k].dtype == v.dtype, k
        np.testing.assert_array_equal(from_parts[k], v, err_msg=k)
    assert merged["phase"].dtype == np.int16 and merged["escape_active"].dtype == bool


def test_a_stalled_vehicle_clock_still_writes_by_wall_time(tmp_path: Path) -> None:
    wall = FakeWall()
    with VehicleLog(tmp_path, "L", wall=wall) as vlog:
        fly(vlog, 3, dt=0.0001)
        assert not list(tmp_path.glob(PART_GLOB))
        wall.t = 0.6
        fly(vlog, 1, t0=100.001)
        assert len(list(tmp_path.glob(PART_GLOB))) == 1


def test_a_killed_companions_parts_merge_with_phase_names_that_grew(tmp_path: Path) -> None:
    vlog = VehicleLog(tmp_path, "F2", wall=FakeWall())
    vlog.__enter__()
    fly(vlog, 40)  # assemble, then go: the early parts only know "assemble"
    vlog.write_part()  # ... and then the process dies without __exit__
    assert vlog._events is not None
    vlog._events.close()  # (the kernel closes a killed process's files)
    assert has_samples(tmp_path) and not (tmp_path / SAMPLES).exists()
    s = load_samples(tmp_path)
    assert s is not None and s["t_s"].size == 40
    names = [str(x) for x in s["phase_names"]]
    assert [names[c] for c in s["phase"][[0, -1]]] == ["assemble", "go"]


def test_a_reused_folder_starts_empty(tmp_path: Path) -> None:
    with VehicleLog(tmp_path, "F1", wall=FakeWall()) as vlog:
        fly(vlog, 30)
    with VehicleLog(tmp_path, "F1", wall=FakeWall()) as vlog:
        fly(vlog, 5)
    s = load_samples(tmp_path)
    assert s is not None and s["t_s"].size == 5


def test_no_folder_keeps_nothing(tmp_path: Path) -> None:
    with VehicleLog(None, "F1", wall=FakeWall()) as vlog:
        fly(vlog, 100)
        assert len(vlog._rows["t_s"]) < 13
    assert vlog.n_samples == 100


def test_the_merged_swarm_forgets_a_vehicle_whose_log_ended(tmp_path: Path) -> None:
    """F2's companion dies 2 s into go (its log stops there); L flies on for 2 s more. The
    merged trajectory does not stand F2 at its last sample after that: unknown is NaN, so no
    contact is counted with a place F2 had left."""
    from companion.fly.merge import LOG_GAP_S, merge_logs
    from companion.mission import load_mission

    mission = load_mission(Path(__file__).resolve().parents[2] / "missions" / "demo.yaml")
    dirs = {vid: tmp_path / vid for vid in mission.vehicle_ids}
    for vid in mission.vehicle_ids:  # 8 s at 25 Hz, go from 4 s
        with VehicleLog(dirs[vid], vid, wall=FakeWall()) as vlog:
            fly(vlog, 200, t0=100.0)
    s = load_samples(dirs["F2"])  # F2's companion killed at 6 s: its log cut there
    assert s is not None
    keep = s["t_s"] < 100.0 + 150 * 0.04
    cut = {k: v[keep] if v.shape[:1] == keep.shape else v for k, v in s.items()}
    np.savez(dirs["F2"] / SAMPLES, **cut)
    traj = merge_logs(mission, dirs)
    assert traj is not None
    f2 = mission.vehicle_ids.index("F2")
    t_abs = traj.t_s + 104.0  # go starts at sample 100 (4 s)
    last = 100.0 + 149 * 0.04
    known = np.isfinite(traj.q_m[:, f2, 0])
    assert known[t_abs <= last].all()
    assert not known[t_abs > last + LOG_GAP_S].any()
    assert np.isfinite(traj.q_m[:, mission.leader_index]).all()


def test_the_arrived_phase_ends_at_its_last_sample() -> None:
    from companion.fly.merge import phase_end, phase_time

    names = np.array(["go", "arrived", "hold"])
    samples = {
        "phase_names": names,
        "phase": np.array([0, 0, 1, 1, 1, 2, 2]),
        "t_s": np.arange(7, dtype=float),
    }
    assert phase_time(samples, "arrived") == 2.0 and phase_end(samples, "arrived") == 4.0
    assert phase_end(samples, "hold") == 6.0, "a stretch that runs to the end"
    assert phase_end(samples, "land") is None
