"""The ``firmware`` emulator against real SITL: the reference profiles replayed through the
emulator, velocity compared with the recordings in tests/data/sitl (bounds in docs/emulator.md)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sim_bridge import reference_traces as rt
from sim_bridge import replay

DATA = Path(__file__).resolve().parents[1] / "data" / "sitl"
FOLDER = {"ardupilot": "arducopter", "px4": "px4"}

#: Upper bounds of the RMS velocity difference emulator - SITL [m/s], per autopilot and case
#: (measured: docs/emulator.md), and of the difference of the tracking errors.
RMS_BOUND = {
    ("ardupilot", "step"): 0.15,
    ("ardupilot", "ramp"): 0.12,
    ("ardupilot", "circle"): 0.12,
    ("ardupilot", "climb"): 0.15,
    ("px4", "step"): 0.4,
    ("px4", "ramp"): 0.4,
    ("px4", "circle"): 0.4,
    ("px4", "climb"): 0.3,
}


def _trace(autopilot: str, case: str) -> rt.Trace:
    path = DATA / FOLDER[autopilot] / f"{case}.csv"
    if not path.exists():
        pytest.skip(f"no SITL recording at {path} (benchmarks/record_sitl_traces.py makes them)")
    return rt.load_trace(path)


@pytest.mark.parametrize(("autopilot", "case"), sorted(RMS_BOUND))
def test_firmware_velocity_response_matches_sitl(autopilot: str, case: str) -> None:
    tr = _trace(autopilot, case)
    fw = replay.compare(replay.fly(autopilot, case, "firmware"), tr.t_s, tr.sp_vel, tr.vel)
    ideal = replay.compare(replay.fly(autopilot, case, "ideal"), tr.t_s, tr.sp_vel, tr.vel)
    assert fw.rms_diff_m_s < RMS_BOUND[(autopilot, case)]
    # The firmware model is closer to the real autopilot than the ideal point mass (PX4's
    # climb is the exception: its vertical loop is slower than modelled, like the ideal lag).
    if (autopilot, case) != ("px4", "climb"):
        assert fw.rms_diff_m_s < ideal.rms_diff_m_s
    # How badly the setpoint is tracked is what a companion feels: within 25 % (or 0.1 m/s).
    assert abs(fw.rms_track_emulated_m_s - fw.rms_track_recorded_m_s) < max(
        0.1, 0.25 * fw.rms_track_recorded_m_s
    )
    if autopilot == "ardupilot" and case in ("step", "climb"):
        # (PX4's rise times differ: SIH settles below the command at once, the model creeps up
        # to it with the integrator; listed in docs/emulator.md.)
        assert abs(fw.rise_emulated_s - fw.rise_recorded_s) < 0.4
    assert abs(fw.overshoot_emulated - fw.overshoot_recorded) < 0.15


def test_profiles_are_what_the_recorder_sends() -> None:
    # The replay uses the shared profile functions: same samples, same rate, same type_mask.
    ts, vel, acc = rt.sampled_profile("ramp")
    assert ts[1] == pytest.approx(1.0 / rt.SETPOINT_HZ)
    assert rt.TYPE_MASK_VEL_ACC == 3079
    k = int(2.0 * rt.SETPOINT_HZ)
    assert vel[k, 0] == pytest.approx(2.0) and acc[k, 0] == pytest.approx(1.0)
    assert np.allclose(rt.integrated_position("step"), (32.0, 0.0, 0.0))
