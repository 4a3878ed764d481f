"""Fly the reference setpoint profiles through the emulator's own code path, without sockets.

``fly(autopilot, case)`` builds an ``Emulator`` (never entered: no sockets, no wall clock),
boots it, takes off to ``TAKEOFF_ALT_M`` the way the SITL recorder does, then hands the
profile's SET_POSITION_TARGET_LOCAL_NED messages to the vehicle's protocol handler at
``SETPOINT_HZ`` and samples the reported (estimated) velocity at the LOCAL_POSITION_NED rate.
``compare`` reduces an emulated and a recorded velocity series to the numbers the tests bound
and ``docs/emulator.md`` lists. ``python -m sim_bridge.replay [DATA_DIR]`` prints them.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav

from . import reference_traces as rt
from .config import DEFAULT_ORIGIN, Config
from .physics import F64
from .server import Emulator
from .vehicle import Mode

SAMPLE_HZ = 30.0  # LOCAL_POSITION_NED rate of the recordings
_GCS = mav.MAVLink(None, srcSystem=255, srcComponent=190)


@dataclass(frozen=True, slots=True)
class Flown:
    """t (n,) [s since the segment start], setpoint velocity (n, 3), reported velocity (n, 3)."""

    t_s: F64
    sp_vel: F64
    vel: F64
    pos: F64


def _emulator(autopilot: str, fidelity: str, seed: int) -> Emulator:
    cfg = Config(
        autopilot=autopilot,
        ids=("v0",),
        starts_enu_m=np.zeros((1, 3)),
        world=DEFAULT_ORIGIN,
        seed=seed,
        boot_s=1.0,
        fidelity=fidelity,
    )
    return Emulator(cfg)


def _command(emu: Emulator, cmd: int, *params: float) -> int:
    p = list(params) + [math.nan] * (7 - len(params))
    msg = _GCS.command_long_encode(1, 1, cmd, 0, *p)
    link = emu.links[0]
    acks = link.handle(msg, emu.now_s, emu.snapshot)
    return int(acks[0].result)


def _setpoint(emu: Emulator, vel: F64, acc: F64) -> None:
    msg = _GCS.set_position_target_local_ned_encode(
        int(emu.now_s * 1000),
        1,
        1,
        rt.FRAME_LOCAL_NED,
        rt.TYPE_MASK_VEL_ACC,
        0.0,
        0.0,
        0.0,
        *(float(x) for x in vel),
        *(float(x) for x in acc),
        0.0,
        0.0,
    )
    emu.links[0].handle(msg, emu.now_s, emu.snapshot)


def _run_until(emu: Emulator, pred: object, limit_s: float) -> None:
    assert callable(pred)
    end = emu.now_s + limit_s
    while not pred() and emu.now_s < end:
        emu.advance(emu.now_s + 0.1)
    if not pred():
        raise RuntimeError(f"condition not reached within {limit_s} s")


def take_off(emu: Emulator, alt_m: float = rt.TAKEOFF_ALT_M) -> None:
    """Boot, arm, take off to ``alt_m`` above home and settle (as the recorder does)."""
    link = emu.links[0]
    veh = link.vehicle
    emu.advance(1.5)
    if emu.cfg.autopilot == "ardupilot":
        assert _command(emu, mav.MAV_CMD_DO_SET_MODE, 1, 4) == 0  # GUIDED
        assert _command(emu, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        assert _command(emu, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, alt_m) == 0
    else:
        alt = link.home_alt_m() + alt_m
        assert (
            _command(emu, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, alt) == 0
        )
        assert _command(emu, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    _run_until(emu, lambda: veh.height_m() > alt_m - 0.2 and veh.mode is not Mode.TAKEOFF, 60.0)
    emu.advance(emu.now_s + 3.0)


def fly(
    autopilot: str,
    case: str,
    fidelity: str = "firmware",
    seed: int = 0,
    params: dict[str, float] | None = None,
) -> Flown:
    """Fly profile ``case`` (see ``reference_traces.PROFILES``) after a takeoff; sample it.

    ``params`` are set (as PARAM_SET would) before the takeoff.
    """
    emu = _emulator(autopilot, fidelity, seed)
    veh = emu.links[0].vehicle
    for name, value in (params or {}).items():
        if not veh.params.set(name, value):
            raise ValueError(f"{name}: not a finite value ({value})")
    take_off(emu)
    ts, vel_sp, acc_sp = rt.sampled_profile(case)
    if autopilot == "px4":
        # Stream first, then switch to OFFBOARD (PX4 refuses it without a stream).
        _setpoint(emu, vel_sp[0], acc_sp[0])
        emu.advance(emu.now_s + 1.0 / rt.SETPOINT_HZ)
        _setpoint(emu, vel_sp[0], acc_sp[0])
        assert _command(emu, mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == 0
    t0 = emu.now_s
    k, j = 0, 0
    out_t, out_sp, out_v, out_p = [], [], [], []
    dt_sample = 1.0 / SAMPLE_HZ
    step = 1.0 / emu.cfg.physics_hz
    end = t0 + rt.duration_s(case)
    p0 = veh.pos.copy()
    while emu.now_s < end - 1e-9:
        t_sp = t0 + ts[k] if k < ts.size else math.inf
        t_smp = t0 + j * dt_sample
        # Physics runs in whole steps: go to the first step at or after the next event.
        nxt = math.ceil((min(t_sp, t_smp) - 1e-9) / step) * step
        emu.advance(nxt + 1e-9)
        if emu.now_s + 1e-9 >= t_sp:
            _setpoint(emu, vel_sp[k], acc_sp[k])
            k += 1
        if emu.now_s + 1e-9 >= t_smp:
            snap = emu.snapshot(geodetic=False)
            out_t.append(emu.now_s - t0)
            out_sp.append(vel_sp[max(k - 1, 0)])
            out_v.append(snap.vel[0].copy())
            out_p.append(snap.pos[0] - p0)
            j += 1
    return Flown(np.array(out_t), np.array(out_sp), np.array(out_v), np.array(out_p))


@dataclass(frozen=True, slots=True)
class Comparison:
    """Velocity response of an emulated run against a recording (the profile's main axis)."""

    rms_diff_m_s: float  # RMS of (emulated - recorded) velocity, all axes, on common times
    rise_emulated_s: float  # 10 %..90 % rise time (of the speed each reaches) on the main axis
    rise_recorded_s: float
    overshoot_emulated: float  # peak beyond the commanded value, fraction of it
    overshoot_recorded: float
    rms_track_emulated_m_s: float  # RMS of (measured - setpoint) velocity
    rms_track_recorded_m_s: float


def _axis(sp: F64) -> int:
    return int(np.argmax(np.max(np.abs(sp), axis=0)))


def rise_time_s(t: F64, v: F64, target: float) -> float:
    """10 %..90 % rise time towards ``target`` (NaN if never reached)."""
    if target == 0:
        return math.nan
    frac = v / target
    above10 = np.nonzero(frac >= 0.1)[0]
    above90 = np.nonzero(frac >= 0.9)[0]
    if above10.size == 0 or above90.size == 0:
        return math.nan
    return float(t[above90[0]] - t[above10[0]])


def _plateau(v: F64, target: float) -> float:
    """The speed a series settles at in the commanded direction (PX4 stays below the command)."""
    along = v * math.copysign(1.0, target)
    return math.copysign(float(np.median(np.sort(along)[-max(1, along.size // 4) :])), target)


def overshoot(v: F64, target: float) -> float:
    if target == 0:
        return math.nan
    return float(max(0.0, np.max(v / target) - 1.0))


def compare(emulated: Flown, t_rec: F64, sp_rec: F64, vel_rec: F64) -> Comparison:
    """Numbers for one case; the recording is resampled onto the emulated times."""
    ok = np.isfinite(sp_rec[:, 0]) & (t_rec >= 0)
    t_rec, sp_rec, vel_rec = t_rec[ok], sp_rec[ok], vel_rec[ok]
    t = emulated.t_s[(emulated.t_s >= t_rec[0]) & (emulated.t_s <= t_rec[-1])]
    sel = np.isin(emulated.t_s, t)
    rec = np.column_stack([np.interp(t, t_rec, vel_rec[:, a]) for a in range(3)])
    emu_v = emulated.vel[sel]
    ax = _axis(emulated.sp_vel)
    target = float(emulated.sp_vel[np.argmax(np.abs(emulated.sp_vel[:, ax])), ax])
    # rise / overshoot over the first phase (until the setpoint first changes direction or ends)
    first = np.abs(emulated.sp_vel[:, ax]) > 0
    last = int(np.nonzero(first)[0][-1]) if first.any() else emulated.t_s.size - 1
    te, ve = emulated.t_s[: last + 1], emulated.vel[: last + 1, ax]
    tr_sel = t_rec <= emulated.t_s[last]
    return Comparison(
        rms_diff_m_s=float(np.sqrt(np.mean(np.sum((emu_v - rec) ** 2, axis=1)))),
        rise_emulated_s=rise_time_s(te, ve, _plateau(ve, target)),
        rise_recorded_s=rise_time_s(
            t_rec[tr_sel], vel_rec[tr_sel, ax], _plateau(vel_rec[tr_sel, ax], target)
        ),
        overshoot_emulated=overshoot(ve, target),
        overshoot_recorded=overshoot(vel_rec[tr_sel, ax], target),
        rms_track_emulated_m_s=float(
            np.sqrt(np.mean(np.sum((emulated.vel - emulated.sp_vel) ** 2, axis=1)))
        ),
        rms_track_recorded_m_s=float(np.sqrt(np.mean(np.sum((vel_rec - sp_rec) ** 2, axis=1)))),
    )


def main(argv: list[str]) -> int:
    data = Path(argv[0]) if argv else Path("tests/data/sitl")
    for autopilot, folder in (("ardupilot", "arducopter"), ("px4", "px4")):
        for case in rt.PROFILES:
            path = data / folder / f"{case}.csv"
            if not path.exists():
                print(f"{autopilot} {case}: no recording at {path}")
                continue
            tr = rt.load_trace(path)
            for fidelity in ("ideal", "firmware"):
                c = compare(fly(autopilot, case, fidelity), tr.t_s, tr.sp_vel, tr.vel)
                print(
                    f"{autopilot:9} {case:6} {fidelity:8} rms_diff {c.rms_diff_m_s:.2f} m/s  "
                    f"rise {c.rise_emulated_s:.2f} s (SITL {c.rise_recorded_s:.2f})  "
                    f"overshoot {c.overshoot_emulated:.0%} (SITL {c.overshoot_recorded:.0%})  "
                    f"tracking rms {c.rms_track_emulated_m_s:.2f} "
                    f"(SITL {c.rms_track_recorded_m_s:.2f}) m/s"
                )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
