"""Vectorised point-mass physics for N vehicles behind a velocity-tracking inner loop (pure numpy).

Every array is indexed by vehicle and expressed in that vehicle's own local NED frame (origin at
its EKF origin): x north, y east, z down [m]. ``step(dt)`` advances all vehicles at once; it never
reads a clock.

Per axis the commanded velocity is ``vel_sp`` (NaN = not given, read as 0) plus, where a position
setpoint is given (``pos_sp`` not NaN), a proportional term towards it. The inner loop is first
order with time constant ``tau_s``: ``a = (v_cmd - v) / tau + acc_sp``, which tracks a reference
exactly when it is fed the reference's own acceleration as ``acc_sp``. An axis with neither a
position nor a velocity setpoint is driven by ``acc_sp`` alone. Velocity commands are clipped to
the horizontal / climb / descent limits, accelerations to the horizontal / vertical limits (the
horizontal ones by norm, keeping the direction). Disarmed vehicles fall; the ground stops them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]
Bool = npt.NDArray[np.bool_]

GRAVITY_M_S2 = 9.80665


def _zeros(n: int, *shape: int) -> F64:
    return np.zeros((n, *shape), dtype=np.float64)


def _full(n: int, value: float, *shape: int) -> F64:
    return np.full((n, *shape), value, dtype=np.float64)


@dataclass
class Physics:
    """State, setpoints and limits of N point masses; mutate the arrays, then ``step(dt)``."""

    n: int
    #: (N, 3) local NED position [m]
    pos: F64 = field(init=False)
    #: (N, 3) local NED velocity [m/s]
    vel: F64 = field(init=False)
    #: (N, 3) local NED acceleration of the last step [m/s^2]
    acc: F64 = field(init=False)
    #: (N,) heading [rad], 0 = north, clockwise positive
    yaw: F64 = field(init=False)
    #: (N,) heading rate of the last step [rad/s]
    yaw_rate: F64 = field(init=False)
    #: (N,) local NED down coordinate of the ground under each vehicle [m]
    ground_d: F64 = field(init=False)
    #: (N, 3) position setpoint, NaN per axis = none [m]
    pos_sp: F64 = field(init=False)
    #: (N, 3) velocity setpoint / feed-forward, NaN per axis = none [m/s]
    vel_sp: F64 = field(init=False)
    #: (N, 3) acceleration feed-forward [m/s^2]
    acc_sp: F64 = field(init=False)
    #: (N,) yaw setpoint, NaN = keep [rad]; (N,) yaw-rate setpoint, NaN = none [rad/s]
    yaw_sp: F64 = field(init=False)
    yaw_rate_sp: F64 = field(init=False)
    #: (N,) motors running (armed)
    armed: Bool = field(init=False)
    #: (N,) limits: horizontal speed, climb and descent speed [m/s], accelerations [m/s^2]
    v_xy_max: F64 = field(init=False)
    v_up_max: F64 = field(init=False)
    v_dn_max: F64 = field(init=False)
    a_xy_max: F64 = field(init=False)
    a_up_max: F64 = field(init=False)
    a_dn_max: F64 = field(init=False)
    #: (N,) velocity-loop lag [s] and position gain [1/s]
    tau_s: F64 = field(init=False)
    k_pos: F64 = field(init=False)
    #: (N,) maximum yaw rate [rad/s]
    yaw_rate_max: F64 = field(init=False)
    #: (N, 3) wind [m/s] (NED) and drag coefficient [1/s]; the inner loop has an integrator
    #: against it (zero when there is no wind)
    wind: F64 = field(init=False)
    drag_per_s: float = 0.0
    #: what the wind pushes with [1/s]: a typical airframe's drag, 0.3 (10 m/s of wind takes
    #: 3 m/s^2, 17 deg of tilt). Apart from ``drag_per_s`` because PX4 SIH's fitted self-drag
    #: (1.0/s) would make 10 m/s of wind a 1 g push, at PX4's 45 deg tilt limit: no PX4 vehicle
    #: could hold its place in it
    wind_push_per_s: float = 0.3
    k_int: float = 0.0
    _integ: F64 = field(init=False)
    #: (N, 3) acceleration the rotors produce beyond hovering, wind not included [m/s^2]
    thrust: F64 = field(init=False)
    #: (N, 3) estimator error: reported/estimated minus true position [m] and velocity [m/s]
    #: (zero unless a firmware estimator model writes them)
    pos_err: F64 = field(init=False)
    vel_err: F64 = field(init=False)
    #: (N,) setpoints go to the controller unshaped (PX4 OFFBOARD; ``firmware`` fidelity only)
    direct_sp: Bool = field(init=False)
    #: (N,) the vehicle rests on the ground (set by ``step``)
    on_ground: Bool = field(init=False)
    t_s: float = 0.0

    def __post_init__(self) -> None:
        n = self.n
        self.pos, self.vel, self.acc = _zeros(n, 3), _zeros(n, 3), _zeros(n, 3)
        self.thrust = _zeros(n, 3)
        self.yaw, self.yaw_rate, self.ground_d = _zeros(n), _zeros(n), _zeros(n)
        self.pos_sp, self.vel_sp = _full(n, np.nan, 3), _full(n, np.nan, 3)
        self.acc_sp = _zeros(n, 3)
        self.yaw_sp, self.yaw_rate_sp = _full(n, np.nan), _full(n, np.nan)
        self.armed = np.zeros(n, dtype=np.bool_)
        self.v_xy_max, self.v_up_max, self.v_dn_max = _full(n, 12.0), _full(n, 3.0), _full(n, 1.5)
        self.a_xy_max, self.a_up_max, self.a_dn_max = _full(n, 3.0), _full(n, 4.0), _full(n, 3.0)
        self.tau_s, self.k_pos = _full(n, 0.25), _full(n, 1.0)
        self.yaw_rate_max = _full(n, np.radians(60.0))
        self.wind = _zeros(n, 3)
        self._integ = _zeros(n, 3)
        self.on_ground = np.ones(n, dtype=np.bool_)
        self.pos_err, self.vel_err = _zeros(n, 3), _zeros(n, 3)
        self.direct_sp = np.zeros(n, dtype=np.bool_)

    def est_pos(self, i: int) -> F64:
        """Estimated (reported) local NED position of vehicle ``i`` [m]."""
        row: F64 = self.pos[i] + self.pos_err[i]
        return row

    def place(self, i: int, pos_ned: F64, yaw_rad: float = 0.0) -> None:
        """Put vehicle ``i`` at rest at ``pos_ned``, which also defines its ground level."""
        self.pos[i] = pos_ned
        self.vel[i] = 0.0
        self.ground_d[i] = pos_ned[2]
        self.yaw[i] = yaw_rad

    def step(self, dt: float) -> None:
        """Advance every vehicle by ``dt`` seconds (semi-implicit Euler), ideal velocity loop."""
        # the loops close on the estimate (the truth plus pos_err / vel_err), as an
        # autopilot's do; the truth is what moves
        pos, vel = self.pos + self.pos_err, self.vel + self.vel_err
        has_pos = ~np.isnan(self.pos_sp)
        has_vel = ~np.isnan(self.vel_sp)
        loop = has_pos | has_vel
        v_cmd = np.where(has_vel, self.vel_sp, 0.0)
        v_cmd = v_cmd + np.where(has_pos, self.k_pos[:, None] * (self.pos_sp - pos), 0.0)
        _clip_norm_xy(v_cmd, self.v_xy_max)
        np.clip(v_cmd[:, 2], -self.v_up_max, self.v_dn_max, out=v_cmd[:, 2])
        err = v_cmd - vel
        a = np.where(loop, err / self.tau_s[:, None], 0.0) + self.acc_sp
        if self.drag_per_s > 0.0:
            self._integ += np.where(loop, err, 0.0) * dt
            np.clip(self._integ, -20.0, 20.0, out=self._integ)
            a += self.k_int * self._integ
        _clip_norm_xy(a, self.a_xy_max)
        np.clip(a[:, 2], -self.a_up_max, self.a_dn_max, out=a[:, 2])
        self._integrate(a, dt, clip_speed=True)

    def step_thrust(self, thrust: F64, dt: float) -> None:
        """Advance every vehicle by ``dt`` with the rotors producing ``thrust``.

        ``thrust``: (N, 3) NED acceleration beyond hovering [m/s^2], as a flight controller
        commands it (``firmware``); wind drag and gravity (disarmed) are added here.
        """
        self._integrate(thrust.copy(), dt, clip_speed=False)

    def _integrate(self, a: F64, dt: float, *, clip_speed: bool) -> None:
        pos, vel = self.pos, self.vel
        # What the rotors produce (besides hovering); the attitude follows from it.
        self.thrust = np.where(self.armed[:, None], a, 0.0)
        if self.drag_per_s > 0.0:
            # the wind does not lift or slide a vehicle standing on the ground (a vertical
            # gust lifted armed, idling PX4 vehicles: "Takeoff detected" before any take-off)
            push = np.where(self.on_ground[:, None], 0.0, self.wind_push_per_s * self.wind)
            a += push - self.drag_per_s * vel
        # Disarmed: no thrust, the vehicle falls.
        a = np.where(self.armed[:, None], a, np.array([0.0, 0.0, GRAVITY_M_S2]))
        vel += a * dt
        if clip_speed:
            # Do not let feed-forward push the speed beyond the limits.
            _clip_norm_xy(vel, self.v_xy_max * 1.05)
        pos += vel * dt
        # Ground contact: nothing goes below the ground; resting vehicles do not slide.
        below = pos[:, 2] >= self.ground_d
        resting = below & (vel[:, 2] >= 0.0)
        pos[:, 2] = np.where(below, self.ground_d, pos[:, 2])
        vel[resting] = 0.0
        a[resting] = 0.0
        self._integ[resting] = 0.0
        self.on_ground = below
        self.acc = a
        self.thrust[resting] = 0.0
        self._step_yaw(dt)
        self.t_s += dt

    def _step_yaw(self, dt: float) -> None:
        lim = self.yaw_rate_max
        err = np.where(np.isnan(self.yaw_sp), 0.0, _wrap(self.yaw_sp - self.yaw))
        rate = np.clip(2.0 * err, -lim, lim)
        rate = np.where(np.isnan(self.yaw_rate_sp), rate, np.clip(self.yaw_rate_sp, -lim, lim))
        rate = np.where(self.armed & ~self.on_ground, rate, 0.0)
        self.yaw = _wrap(self.yaw + rate * dt)
        self.yaw_rate = rate

    def attitude(self) -> tuple[F64, F64]:
        """(roll, pitch) [rad] of each vehicle, from the tilt its thrust needs."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        a = self.thrust
        fwd = c * a[:, 0] + s * a[:, 1]
        right = -s * a[:, 0] + c * a[:, 1]
        lift = np.maximum(GRAVITY_M_S2 - a[:, 2], 0.5)
        pitch = -np.arctan2(fwd, lift)
        roll = np.arctan2(right, lift)
        grounded = self.on_ground
        return np.where(grounded, 0.0, roll), np.where(grounded, 0.0, pitch)


def _wrap(angle: F64) -> F64:
    return np.asarray((angle + np.pi) % (2.0 * np.pi) - np.pi, dtype=np.float64)


def _clip_norm_xy(v: F64, limit: F64) -> None:
    """Scale the horizontal part of each row of ``v`` down to ``limit`` (keeps the direction)."""
    norm = np.hypot(v[:, 0], v[:, 1])
    scale = np.where(norm > limit, limit / np.maximum(norm, 1e-12), 1.0)
    v[:, 0] *= scale
    v[:, 1] *= scale
