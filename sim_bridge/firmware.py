"""The ``firmware`` fidelity: each autopilot's position controller and estimator error (pure numpy).

Between a setpoint and the motion real firmware puts a kinematic shaper, a PID on the
*estimated* state, an attitude loop with lag and an estimator that is never exact. This module
models those, vectorised over N vehicles of one personality; ``Physics.step_thrust`` then moves
the true state. Everything reads the setpoints and limits the ``Vehicle`` writes into
``Physics`` (``pos_sp``, ``vel_sp``, ``acc_sp``, ``v_*_max``, ``a_*_max``) plus the per-vehicle
``shaped`` flag, and the gains from each vehicle's ``ParamStore`` (the autopilot's own names):

- ArduCopter (AC_PosControl): every target, velocity or position, goes through the
  jerk-limited, acceleration-limited kinematic shaper (``shape_vel_accel_xy`` /
  ``shape_pos_vel_accel_xy`` of AP_Math/control.cpp; WPNAV_ACCEL, PSC_JERK_XY, WPNAV_ACCEL_Z,
  PSC_JERK_Z); the shaped target is tracked with PSC_POSXY_P and the PSC_VELXY_P/I/D PID, the
  result limited to ANGLE_MAX and delayed by the attitude loop (ATC_INPUT_TC).
- PX4 (mc_pos_control PositionControl): OFFBOARD setpoints go straight to the P position loop
  (MPC_XY_P, MPC_Z_P) and the velocity PID (MPC_XY_VEL_P/I/D_ACC, MPC_Z_VEL_P/I/D_ACC) with the
  acceleration feed-forward, limited by the tilt (MPC_TILTMAX_AIR) and delayed by the attitude
  loop (MC_ROLL_P); auto modes (takeoff, hold, RTL, land, goto) are shaped first with MPC_ACC_HOR
  and MPC_JERK_AUTO, as its FlightTaskAuto does.

Estimator error (``Estimator``): per axis a Gauss-Markov velocity error integrated into a
position error that the GPS pulls back with a time constant of several seconds, so the reported
position wanders slowly (PX4 about +-0.5 m, ArduCopter a few cm) and the reported velocity is
off by tenths (PX4) / hundredths (ArduCopter) of a m/s. The controllers hold the *estimate*, so
the true vehicle wanders.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .params import ParamStore
from .physics import F64, GRAVITY_M_S2, Bool, Physics

# ------------------------------------------------------------------------------ estimator


@dataclass(frozen=True, slots=True)
class EstimatorSpec:
    """Size and time constants of one autopilot's estimator error (1 sigma per axis).

    ``coupled``: the position error is the integral of the velocity error, pulled back by
    GPS with ``pos_tau_s`` (the estimate is self-consistent, ArduCopter EKF3); otherwise both
    are independent Gauss-Markov processes (PX4 EKF2 in SIH: d(position)/dt and the reported
    velocity disagree by 0.1-0.45 m/s rms in the recordings).
    """

    vel_sigma_xy_m_s: float
    vel_sigma_z_m_s: float
    vel_tau_s: float  # correlation time of the velocity error [s]
    pos_tau_s: float  # time constant of the position error [s]
    coupled: bool
    pos_sigma_xy_m: float = 0.0  # independent position error (``coupled`` False) [m]
    pos_sigma_z_m: float = 0.0

    def pos_sigma_m(self, vel_sigma_m_s: float, pos_sigma_m: float) -> float:
        """Stationary 1-sigma position error [m]."""
        if not self.coupled:
            return pos_sigma_m
        return vel_sigma_m_s * math.sqrt(self.vel_tau_s * self.pos_tau_s)


#: PX4 EKF2 in SIH: position error ~0.25 m 1-sigma (+-0.5 m), velocity ~0.15 m/s, independent.
PX4_ESTIMATOR = EstimatorSpec(
    vel_sigma_xy_m_s=0.15,
    vel_sigma_z_m_s=0.08,
    vel_tau_s=1.5,
    pos_tau_s=6.0,
    coupled=False,
    pos_sigma_xy_m=0.25,
    pos_sigma_z_m=0.12,
)
#: ArduCopter EKF3 in SITL, self-consistent: the recorded GUIDED hover reports 3-5 mm of
#: position std and 0.003-0.005 m/s of velocity std (tests/data/sitl/arducopter), while the
#: truth wanders 5-10 cm under the held estimate (the 6-12 cm the first SITL flights saw).
#: A slow error (20 s) of 1 cm/s gives both: the controller holds the estimate, the airframe
#: follows the error. A 3 cm/s, 4 s error doubled the emulator's velocity error in flight.
ARDU_ESTIMATOR = EstimatorSpec(
    vel_sigma_xy_m_s=0.01, vel_sigma_z_m_s=0.005, vel_tau_s=2.0, pos_tau_s=20.0, coupled=True
)


class Estimator:
    """Estimator error of N vehicles, advanced on simulated time from an injected RNG."""

    def __init__(self, spec: EstimatorSpec, n: int, rng: np.random.Generator) -> None:
        self.spec = spec
        self.rng = rng
        self.sigma_v = np.array(
            [spec.vel_sigma_xy_m_s, spec.vel_sigma_xy_m_s, spec.vel_sigma_z_m_s]
        )
        ps = (spec.pos_sigma_xy_m, spec.pos_sigma_xy_m, spec.pos_sigma_z_m)
        self.sigma_p = np.array(
            [spec.pos_sigma_m(float(v), p) for v, p in zip(self.sigma_v, ps, strict=True)]
        )
        # Start from the stationary distribution: the estimate is already off at boot.
        self.vel_err = rng.standard_normal((n, 3)) * self.sigma_v
        self.pos_err = rng.standard_normal((n, 3)) * self.sigma_p

    def advance(self, dt: float) -> None:
        s = self.spec
        a = math.exp(-dt / s.vel_tau_s)
        noise = self.rng.standard_normal(self.vel_err.shape)
        self.vel_err = a * self.vel_err + self.sigma_v * math.sqrt(1.0 - a * a) * noise
        if s.coupled:
            # d(pos_err)/dt = vel_err - pos_err / tau_p: the estimate integrates its velocity.
            self.pos_err += (self.vel_err - self.pos_err / s.pos_tau_s) * dt
        else:
            b = math.exp(-dt / s.pos_tau_s)
            noise = self.rng.standard_normal(self.pos_err.shape)
            self.pos_err = b * self.pos_err + self.sigma_p * math.sqrt(1.0 - b * b) * noise


# ------------------------------------------------------------------------------ shaping


def _norm2(v: F64) -> F64:
    return np.asarray(np.hypot(v[:, 0], v[:, 1]), dtype=np.float64)


def _limit2(v: F64, limit: F64) -> F64:
    """Rows of the (N, 2) ``v`` scaled down to length ``limit`` (N,) where longer."""
    n = _norm2(v)
    scale = np.where(n > limit, limit / np.maximum(n, 1e-12), 1.0)
    return np.asarray(v * scale[:, None], dtype=np.float64)


def sqrt_controller(error: F64, p: F64, second_ord_lim: F64, dt: float) -> F64:
    """ArduPilot's sqrt_controller, element-wise: linear near 0, sqrt beyond (AP_Math)."""
    p = np.maximum(p, 1e-9)
    lim = np.maximum(second_ord_lim, 1e-9)
    linear_dist = lim / (p * p)
    mag = np.abs(error)
    out = np.where(
        mag > linear_dist,
        np.sqrt(2.0 * lim * np.maximum(mag - linear_dist / 2.0, 0.0)),
        mag * p,
    )
    if dt > 0.0:  # do not overshoot the error within one step
        out = np.minimum(out, mag / dt)
    return np.asarray(np.sign(error) * out, dtype=np.float64)


def sqrt_controller_2d(error: F64, p: F64, lim: F64, dt: float) -> F64:
    """2-D sqrt_controller: the scalar one on the length, the direction kept."""
    n = _norm2(error)
    corr = sqrt_controller(n, p, lim, dt)
    scale = np.where(n > 1e-12, corr / np.maximum(n, 1e-12), 0.0)
    return np.asarray(error * scale[:, None], dtype=np.float64)


def shape_accel(accel_in: F64, accel: F64, jerk_max: F64, dt: float) -> F64:
    """The acceleration moved towards ``accel_in`` by at most jerk_max dt (per row, 2-D norm)."""
    delta = accel_in - accel
    if accel.ndim == 2:
        return accel + _limit2(delta, jerk_max * dt)
    return np.asarray(accel + np.clip(delta, -jerk_max * dt, jerk_max * dt), dtype=np.float64)


def shape_vel_accel_xy(
    vel_in: F64, accel_in: F64, vel: F64, accel: F64, accel_max: F64, jerk_max: F64, dt: float
) -> F64:
    """shape_vel_accel_xy (limit_total false): the next (N, 2) target acceleration."""
    kpa = jerk_max / np.maximum(accel_max, 1e-9)
    a_t = sqrt_controller_2d(vel_in - vel, kpa, jerk_max, dt)
    a_t = _limit2(a_t, accel_max) + accel_in
    return shape_accel(a_t, accel, jerk_max, dt)


def shape_pos_vel_accel_xy(
    pos_in: F64,
    vel_in: F64,
    accel_in: F64,
    pos: F64,
    vel: F64,
    accel: F64,
    vel_max: F64,
    accel_max: F64,
    jerk_max: F64,
    dt: float,
) -> F64:
    """shape_pos_vel_accel_xy: the next (N, 2) target acceleration towards ``pos_in``."""
    kpv = 0.5 * jerk_max / np.maximum(accel_max, 1e-9)
    v_t = sqrt_controller_2d(pos_in - pos, kpv, 0.5 * accel_max, dt)
    v_t = _limit2(v_t, vel_max) + vel_in
    return shape_vel_accel_xy(v_t, accel_in, vel, accel, accel_max, jerk_max, dt)


def shape_vel_accel_z(
    vel_in: F64,
    accel_in: F64,
    vel: F64,
    accel: F64,
    a_up: F64,
    a_dn: F64,
    jerk_max: F64,
    dt: float,
) -> F64:
    """shape_vel_accel on the down axis (a_up, a_dn > 0: limits upwards and downwards)."""
    err = vel_in - vel
    kpa = jerk_max / np.where(err > 0, a_dn, a_up)
    a_t = np.clip(sqrt_controller(err, kpa, jerk_max, dt), -a_up, a_dn) + accel_in
    return shape_accel(a_t, accel, jerk_max, dt)


def shape_pos_vel_accel_z(
    pos_in: F64,
    vel_in: F64,
    accel_in: F64,
    pos: F64,
    vel: F64,
    accel: F64,
    v_up: F64,
    v_dn: F64,
    a_up: F64,
    a_dn: F64,
    jerk_max: F64,
    dt: float,
) -> F64:
    """shape_pos_vel_accel on the down axis; the velocity correction limited to -v_up..v_dn."""
    err = pos_in - pos
    # braking towards the target uses the acceleration limit of the other direction
    a_tc = np.where(err > 0, 0.5 * a_up, 0.5 * a_dn)
    kpv = np.where(err > 0, 0.5 * jerk_max / a_up, 0.5 * jerk_max / a_dn)
    v_t = np.clip(sqrt_controller(err, kpv, a_tc, dt), -v_up, v_dn) + vel_in
    return shape_vel_accel_z(v_t, accel_in, vel, accel, a_up, a_dn, jerk_max, dt)


# ------------------------------------------------------------------------------ controllers


def _arr(n: int, value: float = 0.0) -> F64:
    return np.full(n, value, dtype=np.float64)


#: PX4's take-off trigger on the ground (FlightTask::_checkTakeoff) [m above, m/s up]
TAKEOFF_ABOVE_M = 0.2
TAKEOFF_CLIMB_M_S = 0.3


class PositionController:
    """Base of the two autopilots' position controllers over N vehicles.

    ``Physics.direct_sp`` (N,) bypasses, per vehicle, the kinematic shaper in front of the PID
    (PX4 OFFBOARD; ArduCopter never). ``thrust(dt)`` returns the (N, 3) acceleration the rotors
    produce this step, after the attitude lag.
    """

    #: parameter names -> attribute names (subclasses)
    PARAMS: dict[str, str] = {}
    #: linear drag of the simulated airframe [1/s] (fitted to the SITL recordings)
    DRAG_PER_S = 0.0

    def __init__(self, phys: Physics) -> None:
        n = phys.n
        self.phys = phys
        self.n = n
        # Kinematic target of the shaper (estimated frame).
        self.t_pos, self.t_vel, self.t_acc = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
        self._active = np.zeros(n, dtype=np.bool_)
        self.integ = np.zeros((n, 3))
        self._prev_err = np.zeros((n, 3))
        self._prev_vel = np.zeros((n, 3))
        self.d_filt = np.zeros((n, 3))
        self.acc_out = np.zeros((n, 3))  # after the attitude lag
        self._versions = [-1] * n
        for attr in set(self.PARAMS.values()):
            setattr(self, attr, _arr(n))

    def load(self, i: int, params: ParamStore) -> None:
        """Copy vehicle ``i``'s gains when its parameters changed (PARAM_SET is honoured)."""
        if self._versions[i] == params.version:
            return
        self._versions[i] = params.version
        for name, attr in self.PARAMS.items():
            getattr(self, attr)[i] = self.convert(name, params[name])

    def convert(self, name: str, value: float) -> float:
        return value

    def reset(self, mask: Bool, est_pos: F64, est_vel: F64) -> None:
        """Restart the shaper from the estimated state (and clear the PID) where ``mask``."""
        self.t_pos[mask] = est_pos[mask]
        self.t_vel[mask] = est_vel[mask]
        self.t_acc[mask] = 0.0
        self.integ[mask] = 0.0
        self._prev_err[mask] = 0.0
        self._prev_vel[mask] = est_vel[mask]
        self.d_filt[mask] = 0.0

    def _shape(
        self,
        est_pos: F64,
        est_vel: F64,
        dt: float,
        jerk_xy: F64,
        jerk_z: F64,
        vel_in: F64 | None = None,
    ) -> None:
        """Advance the kinematic target towards the setpoints (where not ``direct_sp``)."""
        ph = self.phys
        has_pos = ~np.isnan(ph.pos_sp)
        if vel_in is None:
            vel_in = np.where(np.isnan(ph.vel_sp), 0.0, ph.vel_sp)
        acc_in = ph.acc_sp
        shaped = ~ph.direct_sp
        if shaped.any():  # (PX4 offboard shapes nothing: every target is its setpoint below)
            self._shape_targets(
                est_pos, est_vel, dt, jerk_xy, jerk_z, vel_in, acc_in, has_pos, shaped
            )
        # Unshaped vehicles (PX4 offboard): the target is the setpoint itself.
        raw_pos = np.where(has_pos, ph.pos_sp, est_pos)
        unsel = ph.direct_sp
        self.t_pos[unsel] = raw_pos[unsel]
        self.t_vel[unsel] = vel_in[unsel]
        self.t_acc[unsel] = acc_in[unsel]

    def _shape_targets(
        self,
        est_pos: F64,
        est_vel: F64,
        dt: float,
        jerk_xy: F64,
        jerk_z: F64,
        vel_in: F64,
        acc_in: F64,
        has_pos: Bool,
        shaped: Bool,
    ) -> None:
        """The kinematic targets of the ``shaped`` vehicles (``~direct_sp``), one step on."""
        ph = self.phys
        # Horizontal: a position target if x/y is given, else a velocity target.
        pos_xy = np.where(has_pos[:, :2], ph.pos_sp[:, :2], self.t_pos[:, :2])
        a_pos = shape_pos_vel_accel_xy(
            pos_xy,
            vel_in[:, :2],
            acc_in[:, :2],
            self.t_pos[:, :2],
            self.t_vel[:, :2],
            self.t_acc[:, :2],
            ph.v_xy_max,
            ph.a_xy_max,
            jerk_xy,
            dt,
        )
        vin = _limit2(vel_in[:, :2], ph.v_xy_max)
        a_vel = shape_vel_accel_xy(
            vin, acc_in[:, :2], self.t_vel[:, :2], self.t_acc[:, :2], ph.a_xy_max, jerk_xy, dt
        )
        a_xy = np.where(has_pos[:, :1], a_pos, a_vel)
        # Vertical.
        pz = np.where(has_pos[:, 2], ph.pos_sp[:, 2], self.t_pos[:, 2])
        a_pz = shape_pos_vel_accel_z(
            pz,
            vel_in[:, 2],
            acc_in[:, 2],
            self.t_pos[:, 2],
            self.t_vel[:, 2],
            self.t_acc[:, 2],
            ph.v_up_max,
            ph.v_dn_max,
            ph.a_up_max,
            ph.a_dn_max,
            jerk_z,
            dt,
        )
        vz_in = np.clip(vel_in[:, 2], -ph.v_up_max, ph.v_dn_max)
        a_vz = shape_vel_accel_z(
            vz_in,
            acc_in[:, 2],
            self.t_vel[:, 2],
            self.t_acc[:, 2],
            ph.a_up_max,
            ph.a_dn_max,
            jerk_z,
            dt,
        )
        a_z = np.where(has_pos[:, 2], a_pz, a_vz)
        new_acc = np.column_stack([a_xy, a_z])
        sel = shaped[:, None]
        self.t_acc = np.where(sel, new_acc, self.t_acc)
        # update_pos_vel_accel: integrate the target; its speed stays within the limits.
        new_vel = self.t_vel + self.t_acc * dt
        new_vel[:, :2] = _limit2(new_vel[:, :2], ph.v_xy_max * 1.0 + 1e-9)
        new_vel[:, 2] = np.clip(new_vel[:, 2], -ph.v_up_max, ph.v_dn_max)
        new_pos = self.t_pos + (self.t_vel + new_vel) * 0.5 * dt
        self.t_vel = np.where(sel, new_vel, self.t_vel)
        self.t_pos = np.where(sel, new_pos, self.t_pos)

    def _attitude_lag(self, acc_cmd: F64, tau_xy: F64, tau_z: F64, dt: float) -> F64:
        k_xy = 1.0 - np.exp(-dt / np.maximum(tau_xy, 1e-3))
        k_z = 1.0 - np.exp(-dt / np.maximum(tau_z, 1e-3))
        k = np.column_stack([k_xy, k_xy, k_z])
        self.acc_out = self.acc_out + k * (acc_cmd - self.acc_out)
        return self.acc_out

    def thrust(self, dt: float) -> F64:
        raise NotImplementedError

    def _begin_step(self) -> tuple[F64, F64, Bool, Bool]:
        """(estimated position, estimated velocity, grounded, restarted) for this step:
        vehicles on the ground or not yet flying restart their shaper and PID from the estimate."""
        ph = self.phys
        est_pos, est_vel = ph.pos + ph.pos_err, ph.vel + ph.vel_err
        ground = self._grounded()
        restart = ground | ~self._active
        if restart.any():
            self.reset(restart, est_pos, est_vel)
            self.acc_out[ground] = 0.0
        self._active = ~ground
        return est_pos, est_vel, ground, restart

    def _ground_idle(self, out: F64, ground: Bool, est_pos: F64) -> F64:
        """A vehicle standing on the ground idles until its setpoint asks it up (PX4's
        takeoff trigger, FlightTask::_checkTakeoff: a position setpoint more than
        ``TAKEOFF_ABOVE_M`` above the estimate, or a climb faster than ``TAKEOFF_CLIMB_M_S``;
        ArduCopter's land_complete likewise holds the throttle down until a take-off). The
        controller alone would lift it: a drifting estimate that seems to sink made the
        velocity loop climb, and an armed vehicle rose 1.6 m in Hold ("Takeoff detected")."""
        ph = self.phys
        with np.errstate(invalid="ignore"):
            want = (ph.pos_sp[:, 2] < est_pos[:, 2] - TAKEOFF_ABOVE_M) | (
                ph.vel_sp[:, 2] < -TAKEOFF_CLIMB_M_S
            )
        idle = ground & (~want | (out[:, 2] >= 0.0))
        return np.where(idle[:, None], 0.0, out)

    def _grounded(self) -> Bool:
        """Vehicles resting on the ground or disarmed: their controllers restart."""
        ph = self.phys
        return np.asarray(~ph.armed | (ph.on_ground & (ph.vel[:, 2] >= 0.0)), dtype=np.bool_)


class ArduPosControl(PositionController):
    """ArduCopter AC_PosControl + attitude lag (GUIDED, LOITER, BRAKE, RTL, LAND, takeoff)."""

    PARAMS = {
        "PSC_JERK_XY": "jerk_xy",
        "PSC_JERK_Z": "jerk_z",
        "PSC_POSXY_P": "kp_pos_xy",
        "PSC_VELXY_P": "kp_vel_xy",
        "PSC_VELXY_I": "ki_vel_xy",
        "PSC_VELXY_D": "kd_vel_xy",
        "PSC_POSZ_P": "kp_pos_z",
        "PSC_VELZ_P": "kp_vel_z",
        "ANGLE_MAX": "a_tilt",
        "ATC_INPUT_TC": "tau_att",
    }
    jerk_xy: F64
    jerk_z: F64
    kp_pos_xy: F64
    kp_vel_xy: F64
    ki_vel_xy: F64
    kd_vel_xy: F64
    kp_pos_z: F64
    kp_vel_z: F64
    a_tilt: F64
    tau_att: F64
    #: PSC_VELXY_IMAX [m/s^2]; the error and D filters (PSC_VELXY_FLTE, _FLTD) [Hz]
    IMAX_M_S2 = 10.0
    FILTER_HZ = 5.0

    def __init__(self, phys: Physics) -> None:
        super().__init__(phys)
        self._vc = np.zeros((self.n, 3))
        self._vc_raw = np.zeros((self.n, 3))
        self._ef = np.zeros((self.n, 3))

    #: the vertical thrust responds faster than the tilt [s]
    TAU_Z_S = 0.05
    #: ArduCopter SITL's quad (``--model +``): fitted to the recorded step/ramp/circle/climb
    DRAG_PER_S = 0.3

    def convert(self, name: str, value: float) -> float:
        if name == "ANGLE_MAX":  # centidegrees -> horizontal acceleration it allows
            return GRAVITY_M_S2 * math.tan(math.radians(min(value, 8000.0) / 100.0))
        return value

    def thrust(self, dt: float) -> F64:
        ph = self.phys
        est_pos, est_vel, ground, restart = self._begin_step()
        # GUIDED extrapolates the commanded velocity with the commanded acceleration between
        # two messages (update_vel_accel_xy on the guided target); a new message overwrites it.
        raw = np.where(np.isnan(ph.vel_sp), 0.0, ph.vel_sp)
        fresh = np.any(raw != self._vc_raw, axis=1) | restart | np.any(~np.isnan(ph.pos_sp), axis=1)
        self._vc = np.where(fresh[:, None], raw, self._vc + ph.acc_sp * dt)
        self._vc_raw = raw
        self._shape(est_pos, est_vel, dt, self.jerk_xy, self.jerk_z, vel_in=self._vc)
        # The position loop is on in every mode, GUIDED velocity targets included: the shaped
        # path p_d is held (sqrt controller, PSC_POSXY_P, limited by WPNAV_ACCEL); a target
        # further than the correction can reach is dragged along.
        err = self.t_pos - est_pos
        emax = 21.25
        n = _norm2(err[:, :2])
        over = n > emax
        if over.any():
            shrink = np.where(over, emax / np.maximum(n, 1e-9), 1.0)
            err[:, :2] *= shrink[:, None]
            self.t_pos[:, :2] = est_pos[:, :2] + err[:, :2]
        v_cor_xy = sqrt_controller_2d(err[:, :2], self.kp_pos_xy, ph.a_xy_max, 0.0)
        v_cor_z = sqrt_controller(
            err[:, 2], self.kp_pos_z, np.minimum(ph.a_up_max, ph.a_dn_max), 0.0
        )
        vel_cmd = self.t_vel + np.column_stack([v_cor_xy, v_cor_z])
        # Velocity PID (AC_PID_2D: error filtered at FLTE, D at FLTD, I limited to IMAX).
        alpha = 1.0 - math.exp(-2.0 * math.pi * self.FILTER_HZ * dt)
        e_new = self._ef + alpha * (vel_cmd - est_vel - self._ef)
        self.d_filt += alpha * ((e_new - self._ef) / dt - self.d_filt)
        self._ef = e_new
        ki = self.ki_vel_xy[:, None]
        self.integ[:, :2] = np.clip(
            self.integ[:, :2] + ki * self._ef[:, :2] * dt, -self.IMAX_M_S2, self.IMAX_M_S2
        )
        acc = np.empty_like(vel_cmd)
        acc[:, :2] = (
            self.kp_vel_xy[:, None] * self._ef[:, :2]
            + self.integ[:, :2]
            + self.kd_vel_xy[:, None] * self.d_filt[:, :2]
            + self.t_acc[:, :2]
        )
        acc[:, 2] = self.kp_vel_z * (vel_cmd[:, 2] - est_vel[:, 2]) + self.t_acc[:, 2]
        acc[:, :2] = _limit2(acc[:, :2], self.a_tilt)
        acc[:, 2] = np.clip(acc[:, 2], -GRAVITY_M_S2, 7.5)
        out = self._attitude_lag(acc, self.tau_att, _arr(self.n, self.TAU_Z_S), dt)
        return self._ground_idle(out, ground, est_pos)

    def reset(self, mask: Bool, est_pos: F64, est_vel: F64) -> None:
        super().reset(mask, est_pos, est_vel)
        self._ef[mask] = 0.0


class Px4PosControl(PositionController):
    """PX4 mc_pos_control (PositionControl) + attitude lag; auto modes shaped first."""

    PARAMS = {
        "MPC_XY_P": "kp_pos_xy",
        "MPC_Z_P": "kp_pos_z",
        "MPC_XY_VEL_P_ACC": "kp_vel_xy",
        "MPC_XY_VEL_I_ACC": "ki_vel_xy",
        "MPC_XY_VEL_D_ACC": "kd_vel_xy",
        "MPC_Z_VEL_P_ACC": "kp_vel_z",
        "MPC_Z_VEL_I_ACC": "ki_vel_z",
        "MPC_Z_VEL_D_ACC": "kd_vel_z",
        "MPC_TILTMAX_AIR": "a_tilt",
        "MPC_JERK_AUTO": "jerk_auto",
        "MC_ROLL_P": "tau_att",
    }
    kp_pos_xy: F64
    kp_pos_z: F64
    kp_vel_xy: F64
    ki_vel_xy: F64
    kd_vel_xy: F64
    kp_vel_z: F64
    ki_vel_z: F64
    kd_vel_z: F64
    a_tilt: F64
    jerk_auto: F64
    tau_att: F64
    TAU_Z_S = 0.05
    #: PX4 SIH's quad settles below the commanded speed (3.5 of 4 m/s): fitted drag
    DRAG_PER_S = 1.0
    #: velocity-derivative filter of the D term (PX4 filters the velocity derivative) [Hz]
    D_FILTER_HZ = 5.0

    def convert(self, name: str, value: float) -> float:
        if name == "MPC_TILTMAX_AIR":  # degrees -> horizontal acceleration it allows
            return GRAVITY_M_S2 * math.tan(math.radians(min(value, 80.0)))
        if name == "MC_ROLL_P":  # attitude P gain -> time constant of the tilt response
            return 1.0 / max(value, 0.5)
        return value

    def thrust(self, dt: float) -> F64:
        ph = self.phys
        est_pos, est_vel, ground, restart = self._begin_step()
        self._shape(est_pos, est_vel, dt, self.jerk_auto, self.jerk_auto)
        # _positionControl: P on the position error plus the velocity feed-forward.
        has_pos = ~np.isnan(ph.pos_sp)
        kp_pos = np.column_stack([self.kp_pos_xy, self.kp_pos_xy, self.kp_pos_z])
        vel_sp = self.t_vel + np.where(has_pos, kp_pos * (self.t_pos - est_pos), 0.0)
        vel_sp[:, :2] = _limit2(vel_sp[:, :2], ph.v_xy_max)
        vel_sp[:, 2] = np.clip(vel_sp[:, 2], -ph.v_up_max, ph.v_dn_max)
        # _velocityControl: PID with D on the (filtered) velocity derivative, plus acc ff.
        err = vel_sp - est_vel
        kp = np.column_stack([self.kp_vel_xy, self.kp_vel_xy, self.kp_vel_z])
        ki = np.column_stack([self.ki_vel_xy, self.ki_vel_xy, self.ki_vel_z])
        kd = np.column_stack([self.kd_vel_xy, self.kd_vel_xy, self.kd_vel_z])
        alpha = 1.0 - math.exp(-2.0 * math.pi * self.D_FILTER_HZ * dt)
        vel_dot = (est_vel - self._prev_vel) / dt
        self._prev_vel = est_vel.copy()
        self.d_filt += alpha * (vel_dot - self.d_filt)
        acc = kp * err + self.integ - kd * self.d_filt + self.t_acc
        # Tilt limit on the horizontal acceleration; anti-windup: integrate only when not
        # saturated (PX4 ARW on the horizontal thrust).
        lim = _limit2(acc[:, :2], self.a_tilt)
        sat = _norm2(acc[:, :2]) > self.a_tilt
        acc[:, :2] = lim
        acc[:, 2] = np.clip(acc[:, 2], -GRAVITY_M_S2, GRAVITY_M_S2 * 0.9)
        grow = ki * err * dt
        grow[sat, :2] = 0.0
        self.integ = np.clip(self.integ + grow, -GRAVITY_M_S2, GRAVITY_M_S2)
        out = self._attitude_lag(acc, self.tau_att, _arr(self.n, self.TAU_Z_S), dt)
        return self._ground_idle(out, ground, est_pos)
