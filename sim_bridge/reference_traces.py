"""Reference traces recorded from real SITL (ArduCopter SITL, PX4 SIH): profiles and loader.

The setpoint profiles are shared by the recorder (``benchmarks/record_sitl_traces.py``) and by
the emulator tests, so both send exactly the same setpoints: profile ``case`` is sampled at
``k / SETPOINT_HZ`` seconds (k = 0, 1, ...) after the segment start, for ``duration_s(case)``
seconds, and each sample is sent as SET_POSITION_TARGET_LOCAL_NED, frame MAV_FRAME_LOCAL_NED,
type_mask ``TYPE_MASK_VEL_ACC`` (velocity + acceleration feed-forward, no position, no yaw).

Each profile is a function of t (seconds since the segment started) returning the NED velocity
[m/s] and the NED acceleration feed-forward [m/s²], both shape (3,). The acceleration is the
derivative of the velocity wherever the velocity is continuous (``ramp`` and ``circle``); the
steps (``step``, ``climb``) have zero feed-forward.

Cases without setpoints: ``hover`` (30 s of the autopilot's own hold: ArduCopter GUIDED
position hold after its takeoff, PX4 AUTO.LOITER) and ``takeoff`` (the autopilot's own
MAV_CMD_NAV_TAKEOFF to ``TAKEOFF_ALT_M``); their trace rows have NaN setpoints.

Trace files (``tests/data/sitl/<autopilot>/<case>.csv``): ``# key: value`` metadata lines
(JSON values), then a CSV header ``TRACE_COLUMNS`` and one row per LOCAL_POSITION_NED sample.
``t_s`` is vehicle time (time_boot_ms) relative to the segment start (the first setpoint of the
profile, or the takeoff command / start of the hover), in the vehicle's clock; rows with t_s < 0
are a short pre-roll. ``sp_*`` is the setpoint last sent before the sample (NaN if none);
``x, y, z`` are LOCAL_POSITION_NED positions relative to the position at the segment start,
``vx, vy, vz`` the measured velocities.

No I/O happens at import; ``load_trace`` reads a file when called.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]

#: Rate at which profiles are sampled and sent [Hz].
SETPOINT_HZ = 25.0
#: SET_POSITION_TARGET_LOCAL_NED type_mask: ignore position (1|2|4), yaw (1024), yaw rate
#: (2048); use velocity and acceleration feed-forward (0x0C07).
TYPE_MASK_VEL_ACC = 3079
#: MAV_FRAME_LOCAL_NED
FRAME_LOCAL_NED = 1
#: Takeoff altitude above home [m].
TAKEOFF_ALT_M = 10.0
#: Length of the hover recording [s].
HOVER_DURATION_S = 30.0
#: Length of the takeoff recording window (the recorder stops earlier once at altitude) [s].
TAKEOFF_MAX_S = 40.0

#: CSV columns of a trace file, in order.
TRACE_COLUMNS: tuple[str, ...] = (
    "t_s",
    "sp_vn",
    "sp_ve",
    "sp_vd",
    "sp_an",
    "sp_ae",
    "sp_ad",
    "x",
    "y",
    "z",
    "vx",
    "vy",
    "vz",
)

#: Autopilot parameters recorded in each trace's metadata.
ARDUCOPTER_PARAMS: tuple[str, ...] = (
    "WPNAV_ACCEL",
    "WPNAV_ACCEL_Z",
    "WPNAV_SPEED",
    "WPNAV_SPEED_UP",
    "WPNAV_SPEED_DN",
    "PSC_JERK_XY",
    "PSC_JERK_Z",
    "PSC_VELXY_P",
    "PSC_POSXY_P",
    "GUID_TIMEOUT",
    "ANGLE_MAX",
    "PILOT_SPEED_UP",
)
#: Name prefixes of further ArduCopter parameters recorded when they exist.
ARDUCOPTER_PARAM_PREFIXES: tuple[str, ...] = ("PSC_", "WPNAV_", "GUID_", "PILOT_")
PX4_PARAMS: tuple[str, ...] = (
    "MPC_ACC_HOR",
    "MPC_ACC_HOR_MAX",
    "MPC_ACC_UP_MAX",
    "MPC_ACC_DOWN_MAX",
    "MPC_JERK_MAX",
    "MPC_JERK_AUTO",
    "MPC_XY_VEL_P_ACC",
    "MPC_XY_VEL_I_ACC",
    "MPC_XY_VEL_D_ACC",
    "MPC_XY_P",
    "MPC_Z_VEL_P_ACC",
    "MPC_TILTMAX_AIR",
    "MPC_XY_VEL_MAX",
    "MPC_TKO_SPEED",
    "MIS_TAKEOFF_ALT",
    "COM_OF_LOSS_T",
)

_ZERO: tuple[float, float, float] = (0.0, 0.0, 0.0)


def _vec(n: float, e: float, d: float) -> F64:
    return np.array([n, e, d], dtype=np.float64)


# --- profiles ----------------------------------------------------------------------------------

STEP_SPEED = 4.0  # m/s north
STEP_T_ON = 1.0
STEP_T_OFF = 9.0
STEP_DURATION = 15.0


def step(t: float) -> tuple[F64, F64]:
    """0 for 1 s, 4 m/s north for 8 s, 0 for 6 s; zero acceleration feed-forward."""
    vn = STEP_SPEED if STEP_T_ON <= t < STEP_T_OFF else 0.0
    return _vec(vn, 0.0, 0.0), _vec(*_ZERO)


RAMP_ACCEL = 1.0  # m/s²
RAMP_SPEED = 5.0  # m/s
RAMP_T_UP = RAMP_SPEED / RAMP_ACCEL  # 5 s
RAMP_T_HOLD = RAMP_T_UP + 4.0  # 9 s
RAMP_T_DOWN = RAMP_T_HOLD + RAMP_SPEED / RAMP_ACCEL  # 14 s
RAMP_DURATION = RAMP_T_DOWN + 5.0  # 19 s


def ramp(t: float) -> tuple[F64, F64]:
    """+1 m/s² north to 5 m/s, hold 4 s, -1 m/s² to 0, then 0 for 5 s (acc ff = dv/dt)."""
    if t < 0.0:
        return _vec(*_ZERO), _vec(*_ZERO)
    if t < RAMP_T_UP:
        return _vec(RAMP_ACCEL * t, 0.0, 0.0), _vec(RAMP_ACCEL, 0.0, 0.0)
    if t < RAMP_T_HOLD:
        return _vec(RAMP_SPEED, 0.0, 0.0), _vec(*_ZERO)
    if t < RAMP_T_DOWN:
        return _vec(RAMP_SPEED - RAMP_ACCEL * (t - RAMP_T_HOLD), 0.0, 0.0), _vec(
            -RAMP_ACCEL, 0.0, 0.0
        )
    return _vec(*_ZERO), _vec(*_ZERO)


CIRCLE_RADIUS = 10.0  # m
CIRCLE_SPEED = 3.0  # m/s
CIRCLE_TURNS = 1.5
CIRCLE_OMEGA = CIRCLE_SPEED / CIRCLE_RADIUS  # rad/s, clockwise seen from above (north -> east)
CIRCLE_T_END = CIRCLE_TURNS * 2.0 * math.pi / CIRCLE_OMEGA  # 10 pi s = 31.4 s
CIRCLE_DURATION = CIRCLE_T_END + 5.0  # then 0 for 5 s


def circle(t: float) -> tuple[F64, F64]:
    """Circle of radius 10 m at 3 m/s, 1.5 turns, started directly heading north and turning
    east (clockwise seen from above); centripetal acceleration feed-forward (0.9 m/s²); then 0
    for 5 s."""
    if t < 0.0 or t >= CIRCLE_T_END:
        return _vec(*_ZERO), _vec(*_ZERO)
    th = CIRCLE_OMEGA * t
    v = _vec(CIRCLE_SPEED * math.cos(th), CIRCLE_SPEED * math.sin(th), 0.0)
    a = _vec(
        -CIRCLE_SPEED * CIRCLE_OMEGA * math.sin(th),
        CIRCLE_SPEED * CIRCLE_OMEGA * math.cos(th),
        0.0,
    )
    return v, a


CLIMB_SPEED = 1.0  # m/s up
CLIMB_T_OFF = 5.0
CLIMB_DURATION = 10.0


def climb(t: float) -> tuple[F64, F64]:
    """1 m/s up (vd = -1) for 5 s, then 0 for 5 s; zero acceleration feed-forward."""
    vd = -CLIMB_SPEED if 0.0 <= t < CLIMB_T_OFF else 0.0
    return _vec(0.0, 0.0, vd), _vec(*_ZERO)


def hover(t: float) -> tuple[F64, F64]:
    """Zero velocity (the recorder sends nothing: the autopilot holds by itself)."""
    del t
    return _vec(*_ZERO), _vec(*_ZERO)


Profile = Callable[[float], tuple[F64, F64]]

#: Setpoint profiles flown with SET_POSITION_TARGET_LOCAL_NED, in recording order.
PROFILES: dict[str, Profile] = {"step": step, "ramp": ramp, "circle": circle, "climb": climb}
#: Length of each profile [s].
DURATIONS_S: dict[str, float] = {
    "step": STEP_DURATION,
    "ramp": RAMP_DURATION,
    "circle": CIRCLE_DURATION,
    "climb": CLIMB_DURATION,
    "hover": HOVER_DURATION_S,
}
#: All recorded cases, in recording order.
CASES: tuple[str, ...] = ("takeoff", "hover", "step", "ramp", "circle", "climb")


def duration_s(case: str) -> float:
    """Length of a profile or the hover [s]."""
    return DURATIONS_S[case]


def setpoint_times(case: str, hz: float = SETPOINT_HZ) -> F64:
    """Times (s since segment start) at which the recorder sends the profile's setpoints."""
    n = math.ceil(DURATIONS_S[case] * hz - 1e-9)
    return np.arange(n, dtype=np.float64) / hz


def sampled_profile(case: str, hz: float = SETPOINT_HZ) -> tuple[F64, F64, F64]:
    """(times (n,), velocities (n, 3), accelerations (n, 3)) exactly as the recorder sends."""
    fn = PROFILES[case]
    ts = setpoint_times(case, hz)
    vel = np.zeros((ts.size, 3))
    acc = np.zeros((ts.size, 3))
    for i, t in enumerate(ts):
        vel[i], acc[i] = fn(float(t))
    return ts, vel, acc


def integrated_position(case: str, hz: float = SETPOINT_HZ) -> F64:
    """NED displacement [m] at the end of the profile if each sampled velocity is held for 1/hz."""
    _, vel, _ = sampled_profile(case, hz)
    return np.asarray(vel.sum(axis=0) / hz, dtype=np.float64)


# --- trace files -------------------------------------------------------------------------------


@dataclass
class Trace:
    """One recorded case: metadata and per-sample columns (all (n,) or (n, 3) float arrays)."""

    autopilot: str
    firmware: str
    case: str
    setpoint_hz: float
    params: dict[str, float | None]
    t_s: F64
    sp_vel: F64
    sp_acc: F64
    pos: F64
    vel: F64
    meta: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.t_s.size)

    @property
    def has_setpoints(self) -> npt.NDArray[np.bool_]:
        """Mask of the rows with a setpoint in force."""
        return np.isfinite(self.sp_vel[:, 0])

    def column(self, name: str) -> F64:
        """One column by its CSV name."""
        idx = TRACE_COLUMNS.index(name)
        table = np.column_stack([self.t_s, self.sp_vel, self.sp_acc, self.pos, self.vel])
        return np.asarray(table[:, idx], dtype=np.float64)


_REQUIRED_META = ("autopilot", "firmware", "case", "setpoint_hz", "params")


def format_trace_header(meta: dict[str, Any]) -> str:
    """Metadata lines (``# key: json``) followed by the CSV header line."""
    lines = [f"# {k}: {json.dumps(v, sort_keys=True)}" for k, v in meta.items()]
    lines.append(",".join(TRACE_COLUMNS))
    return "\n".join(lines) + "\n"


def load_trace(path: str | Path) -> Trace:
    """Read a trace file written by the recorder."""
    text = Path(path).read_text(encoding="utf-8")
    meta: dict[str, Any] = {}
    rows: list[list[float]] = []
    header: list[str] | None = None
    for raw in text.splitlines():
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#"):
            key, sep, value = line[1:].partition(":")
            if not sep:
                raise ValueError(f"{path}: metadata line without ':': {raw!r}")
            meta[key.strip()] = json.loads(value.strip())
            continue
        if header is None:
            header = [c.strip() for c in line.split(",")]
            if tuple(header) != TRACE_COLUMNS:
                raise ValueError(f"{path}: unexpected columns {header}")
            continue
        cells = line.split(",")
        if len(cells) != len(TRACE_COLUMNS):
            raise ValueError(f"{path}: row with {len(cells)} cells: {raw!r}")
        rows.append([float(c) for c in cells])
    if header is None:
        raise ValueError(f"{path}: no CSV header")
    missing = [k for k in _REQUIRED_META if k not in meta]
    if missing:
        raise ValueError(f"{path}: missing metadata {missing}")
    data = np.array(rows, dtype=np.float64).reshape(-1, len(TRACE_COLUMNS))
    params_raw = meta.pop("params")
    params = {str(k): (None if v is None else float(v)) for k, v in dict(params_raw).items()}
    return Trace(
        autopilot=str(meta.pop("autopilot")),
        firmware=str(meta.pop("firmware")),
        case=str(meta.pop("case")),
        setpoint_hz=float(meta.pop("setpoint_hz")),
        params=params,
        t_s=np.ascontiguousarray(data[:, 0]),
        sp_vel=np.ascontiguousarray(data[:, 1:4]),
        sp_acc=np.ascontiguousarray(data[:, 4:7]),
        pos=np.ascontiguousarray(data[:, 7:10]),
        vel=np.ascontiguousarray(data[:, 10:13]),
        meta=meta,
    )
