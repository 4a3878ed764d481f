"""One vehicle's control step: world state -> IAPF core -> reference model -> setpoint (pure)."""

from __future__ import annotations

import dataclasses
import threading
from collections import deque
from dataclasses import dataclass
from typing import Literal

import numpy as np

from companion.core.control import control_step
from companion.core.forces import limit_velocity, saturate
from companion.core.guide import plan
from companion.core.params import GUIDE_FLOOR_M, with_extra_balls
from companion.core.types import BoolArray, ControlParams, EscapeState, FloatArray

# stop: the formation law with the leader's target moved to where it can stop (a swarm hold or
# land before the autopilot takes over), so everyone stops while still avoiding the others
Mode = Literal["hold_point", "assemble", "go", "stop"]
DELAY_OK_S = 0.4  # command delay up to which the position correction keeps its full gain
# the governor: above this command delay the reference's speed and acceleration limits fall
# as GOVERNOR_DELAY_S / delay (not below GOVERNOR_MIN), so what the vehicle does in the time
# it is blind (speed x delay, acceleration x delay^2 / 2) stays what it is at this delay
GOVERNOR_DELAY_S = 0.3
GOVERNOR_MIN = 0.3
Balls = tuple[FloatArray, FloatArray]  # centres (K, 3) [m], radii (K,) [m]


@dataclass(frozen=True, slots=True)
class Setpoint:
    """What goes to the autopilot and to the log for one tick (mission ENU, SI).

    vel_m_s / acc_m_s2: the reference velocity and its acceleration feed-forward, after the
    limits and the geofence; u_m_s2: the core's saturated command for this vehicle; forces
    and goal: this vehicle's rows of the core output; tracking_error_m: ||q - slot|| (NaN for
    the leader or without the leader's state).
    """

    vel_m_s: FloatArray
    acc_m_s2: FloatArray
    u_m_s2: FloatArray
    f_attract: FloatArray
    f_repulse: FloatArray
    f_formation: FloatArray
    f_escape: FloatArray
    escape_active: bool
    escape_axis: FloatArray | None
    goal_m: FloatArray
    tracking_error_m: float
    clearance_m: float
    resynced: bool
    # the reference at this tick's time (+ ahead_s), before it is advanced (what the neighbours
    # see, with the tick's timestamp: the advanced one is dt in the future, and neighbours that
    # see the leader dt ahead made it overshoot the target by twice the ideal model's 2.7 m)
    q_ref_m: FloatArray
    v_ref_m_s: FloatArray
    ref_ahead_s: float = 0.0  # q_ref_m / v_ref_m_s are at the tick's time + this


@dataclass(frozen=True, slots=True)
class Shaping:
    """The accelerations the autopilot follows: the reference keeps its acceleration within
    ``a_xy_m_s2`` (horizontal, by norm) and ``a_z_m_s2`` (ArduCopter GUIDED shapes setpoints
    with WPNAV_ACCEL / WPNAV_ACCEL_Z; PX4 flies its own trajectories within MPC_ACC_HOR /
    MPC_ACC_DOWN_MAX). The feed-forward is always the reference's own acceleration.

    The reference is not jerk-limited: a jerk limit is a lag inside the formation loop, and
    with the paper's stiff formation gains (about 5 s^-2 against k_d = 1.5) a lag of a few
    tenths of a second makes the formation oscillate (tried: collisions on the emulator).
    The swarm's references stay the ideal model, coupled among themselves (neighbours'
    references on the bus); each autopilot's own shaping and lag only make its vehicle
    trail its reference, which the position correction in the setpoint takes up.
    """

    a_xy_m_s2: float
    a_z_m_s2: float
    # what the horizontal acceleration feed-forward is multiplied by on the wire (the runtime
    # does it; ``Setpoint.acc_m_s2`` stays the reference's own acceleration): PX4's
    # velocity loop subtracts D times the measured acceleration, so it follows a feed-forward
    # a only as a / (1 + D); 1 + MPC_XY_VEL_D_ACC (1.2) makes up for it. ArduCopter adds the
    # feed-forward after its shaping as it is: 1.
    ff_gain_xy: float = 1.0
    # the velocity setpoint leads the reference by this much (v_ref + lead * a_ref): PX4's
    # velocity loop, with no position loop behind it in OFFBOARD, follows its setpoint like a
    # first-order lag of (1 + D) / P = 0.67 s (SITL: 0.58 s on a step), which made the leader
    # overshoot the target by 4.5 m instead of the ideal 2.7 m (3.4 m with the lead; the rest
    # was drag, which the runtime now feeds forward: fly/drag.py). ArduCopter holds the path it
    # shapes: 0.
    lead_s: float = 0.0
    # the measured drag (fly/drag.py) goes into the acceleration feed-forward: PX4 adds the
    # feed-forward to its velocity loop's output as a force, so c * v_sp there holds the speed
    # against drag instead of its slow integrator. ArduCopter integrates the feed-forward into
    # the path it shapes (input_vel_accel_NE: the target velocity advances by it), so a drag
    # term there runs the path ahead (tried on SITL: 3 collisions, 8.8 m overshoot); its position
    # loop on the shaped path takes up drag by itself: False.
    drag_ff: bool = False


@dataclass(frozen=True, slots=True)
class World:
    """Positions (N, 3) [m] and velocities (N, 3) [m/s] in mission ENU at time t_s, with the
    ``present`` (N,) mask: this vehicle plus the neighbours heard recently enough."""

    t_s: float
    q_m: FloatArray
    v_m_s: FloatArray
    present: BoolArray


def ground_floor(p: ControlParams, start_z_m: list[float]) -> tuple[FloatArray, FloatArray] | None:
    """Without a geofence, the box the law's setpoints brake before: above a floor of
    ``GUIDE_FLOOR_M`` (2 m; half the lowest altitude the mission flies at, the starts'
    ``start_z_m``, the target and the slots there, when that is lower; none when it is at the
    ground), unbounded elsewhere. Take-off and landing are the autopilot's: the law never
    needs to go lower, and without it nothing kept a vehicle off the ground (a follower pushed
    down out of a lost neighbour's ball flew into it)."""
    at_target = p.target_m[2] + p.offsets_m[:, 2]
    lowest = min([*start_z_m, float(p.target_m[2]), float(at_target.min())])
    floor = min(GUIDE_FLOOR_M, 0.5 * lowest)
    if floor <= 0.0:
        return None
    return np.array([-np.inf, -np.inf, floor]), np.full(3, np.inf)


# how long a tick waits for the guide's plan [wall s]: on a real autopilot's clock a tick must
# not stall the setpoint stream; in lockstep the emulator's clock waits for the answer (up to
# its --lockstep-wait-s, 2 s), so the tick waits too and the flight does not depend on how busy
# the machine is (a plan of tens of balls takes tens of ms, whatever the load, well inside)
GUIDE_WAIT_S = 0.02
GUIDE_WAIT_LOCKSTEP_S = 1.0


class BackgroundPlanner:
    """Plans the leader's guide (companion.core.guide.plan) off the control loop: the search
    takes 10-50 ms among tens of balls but seconds among hundreds, and a tick that long would
    stop the setpoint stream (PX4 leaves OFFBOARD after COM_OF_LOSS_T, 1 s). A call starts a
    plan in a daemon thread and waits ``wait_s`` for it (the common case: the answer in the
    same tick, as the simulator's); later calls take the result once it is there, None until
    then (the guide keeps its old path meanwhile). A daemon thread: a plan still running
    does not hold up the exit after Ctrl-C."""

    def __init__(self, wait_s: float = GUIDE_WAIT_S) -> None:
        self.wait_s = wait_s
        self._done = threading.Event()
        self._busy = False
        self._result: FloatArray | None = None
        self.plans = 0  # finished
        self.late = 0  # answered after the tick that asked

    def __call__(self, params: ControlParams, q: FloatArray) -> FloatArray | None:
        wait = 0.0
        if not self._busy:
            self._busy, wait = True, self.wait_s
            self._done.clear()
            threading.Thread(
                target=self._work, args=(params, q.copy()), name="guide-plan", daemon=True
            ).start()
        if not self._done.wait(wait):
            return None
        self._busy = False
        self.plans += 1
        self.late += int(wait == 0.0)
        out, self._result = self._result, None
        return out

    def _work(self, params: ControlParams, q: FloatArray) -> None:
        try:
            self._result = plan(params, q)
        except Exception:  # a guide is only a pull point: the straight line will do
            self._result = np.stack([q, np.asarray(params.target_m, dtype=float)])
        finally:
            self._done.set()


def _unguided(params: ControlParams) -> ControlParams:
    """``params`` without the leader's guide (companion.core.guide)."""
    if not params.escape.guide:
        return params
    return dataclasses.replace(params, escape=dataclasses.replace(params.escape, guide=False))


class Controller:
    """The control law for vehicle ``index`` of the mission, with its reference model.

    The reference (q_ref, v_ref) is the paper's ideal vehicle q'' = u: the core evaluates this
    vehicle's forces at its reference state (neighbours at their measured, extrapolated states)
    and the reference is integrated semi-implicitly on vehicle time. It is seeded from the
    measured state and re-seeded on it when they differ by more than ``resync_m`` or
    ``resync_m_s``; the runtime keeps the mission's limits within the autopilot's own, so a
    reference the vehicle can follow does not diverge. The setpoint is v_ref + k_pos (q_ref - q) with dv_ref/dt as acceleration
    feed-forward, within v_max / climb / descent / a_max and braking before the geofence.
    """

    def __init__(
        self,
        params: ControlParams,
        index: int,
        *,
        start_m: FloatArray,
        geofence: tuple[FloatArray, FloatArray] | None,
        resync_m_s: float = 2.5,
        resync_m: float = 3.0,
        position_gain: float = 1.0,
        hold_gain: float = 1.0,
        shaping: Shaping | None = None,
        guide_wait_s: float = GUIDE_WAIT_S,
    ) -> None:
        self.p = params
        self.i = index
        self.is_leader = index == params.leader
        # the guide bends only the leader's pull toward the target: a follower's command does
        # not depend on it, and the assembly (to the start) and a stop (to where the leader
        # can brake) have no target to be guided to, so they skip its path search
        self._law = params if self.is_leader else _unguided(params)
        self.planner = (
            BackgroundPlanner(guide_wait_s) if self.is_leader and params.escape.guide else None
        )
        self._assemble_params = dataclasses.replace(
            _unguided(params), target_m=np.asarray(start_m, dtype=float)
        )
        self._fence = geofence
        self._resync = resync_m_s
        self._resync_pos = resync_m
        self._k_pos = position_gain
        self._shaping = shaping or Shaping(params.a_max_m_s2, params.a_max_m_s2)
        self._k_hold = hold_gain
        self.escape = EscapeState.initial(params.n)
        self._v_ref: FloatArray | None = None
        self._q_ref: FloatArray | None = None
        self._t_prev: float | None = None
        self.hold_point: FloatArray | None = None  # None: hold where the vehicle is
        self._brake_point: FloatArray | None = None
        self.stop_point: FloatArray | None = None  # mode stop: None = where it can stop from here
        self._stop_params: ControlParams | None = None
        self.resyncs = 0
        self.governor = 1.0  # the last tick's speed/acceleration factor (1: not limited)
        self._balls_key: tuple[int, bytes, bytes] | None = None
        self._balls_params: ControlParams | None = None
        # (time, q_ref, v_ref) of the last second: what the reference was when a (late)
        # measurement was taken
        self._history: deque[tuple[float, FloatArray, FloatArray]] = deque()

    def reset_reference(self) -> None:
        self._q_ref = None
        self._v_ref = None
        self._t_prev = None
        self._history.clear()

    def _reference_at(self, t: float) -> tuple[FloatArray, FloatArray] | None:
        """The reference at time ``t`` (linear between the ticks around it), None when ``t``
        is older than the history."""
        h = self._history
        if not h or t < h[0][0] - 1e-9:
            return None
        for k in range(len(h) - 1, -1, -1):
            tk, qk, vk = h[k]
            if tk <= t + 1e-9:
                if k + 1 < len(h):
                    t1, q1, v1 = h[k + 1]
                    w = (t - tk) / (t1 - tk) if t1 > tk else 0.0
                    return qk + w * (q1 - qk), vk + w * (v1 - vk)
                return qk + (t - tk) * vk, vk
        return None

    def begin_stop(self) -> None:
        """A stop starts (mode stop): its point is taken afresh at the next tick."""
        self.stop_point = None
        self._stop_params = None

    def _stopping_params(self, q_i: FloatArray, v_i: FloatArray) -> ControlParams:
        """The leader's law with its target where it comes to rest braking at half its
        acceleration limit from here (fixed at the first stop tick)."""
        if self.stop_point is None or self._stop_params is None:
            if self.stop_point is None:
                a = 0.5 * self.p.a_max_m_s2
                self.stop_point = q_i + v_i * float(np.linalg.norm(v_i)) / (2.0 * a)
            self._stop_params = dataclasses.replace(
                _unguided(self.p), target_m=self.stop_point.copy()
            )
        return self._stop_params

    def _with_balls(self, params: ControlParams, balls: Balls | None) -> ControlParams:
        """``params`` with the extra balls (cached: they change about once a second)."""
        if balls is None or balls[1].size == 0:
            return params
        key = (id(params), balls[0].round(2).tobytes(), balls[1].round(2).tobytes())
        if self._balls_key != key:
            self._balls_key = key
            self._balls_params = with_extra_balls(params, balls[0], balls[1])
        assert self._balls_params is not None
        return self._balls_params

    def step(
        self,
        world: World,
        mode: Mode,
        leader_axis: tuple[FloatArray, bool] | None = None,
        extra_balls: Balls | None = None,
        ahead_s: float = 0.0,
    ) -> Setpoint:
        """One tick; ``extra_balls`` (centres (K, 3), radii (K,)) are obstacles beyond the
        mission's, e.g. vehicles that went silent.

        ``ahead_s``: how long after the measurement (taken at ``world.t_s``) this setpoint
        takes effect on the vehicle (the link's round trip). The reference runs that far
        ahead of the measurement, the neighbours in ``world`` are expected at that time too,
        and the measurement is compared with the reference as it was when it was taken, so
        a late link neither looks like a lagging vehicle nor delays the reference."""
        i, p = self.i, self.p
        q_i, v_i = world.q_m[i], world.v_m_s[i]
        ahead = max(0.0, ahead_s)
        t_eff = world.t_s + ahead
        if self._t_prev is not None and t_eff < self._t_prev - 1.0:
            self.reset_reference()  # the vehicle's clock went back (a reboot): start over
        if self._t_prev is not None and t_eff < self._t_prev:
            # the measured delay shrank: the reference does not go back in time (its history
            # stays in order); it waits for the measurement to catch up
            t_eff = self._t_prev
            ahead = t_eff - world.t_s
        dt = 0.0 if self._t_prev is None else min(max(0.0, t_eff - self._t_prev), 0.2)
        self._t_prev = t_eff
        zero = np.zeros(3)
        leader_present = bool(world.present[p.leader])
        err = float("nan")
        if not self.is_leader and leader_present:
            slot = world.q_m[p.leader] + p.offsets_m[i]
            err = float(np.linalg.norm(q_i - slot))
        # the reference: the ideal vehicle q'' = u, seeded from (and re-synced to) the measurement
        resynced = False
        then = self._reference_at(world.t_s) if self._q_ref is not None else None
        if (
            self._q_ref is None
            or self._v_ref is None
            or then is None
            or float(np.linalg.norm(then[0] - q_i)) > self._resync_pos
            or float(np.linalg.norm(then[1] - v_i)) > self._resync
        ):
            # (re)seed on the measurement, carried forward to when the setpoint acts: a
            # reference the vehicle does not follow (a gust, a pilot, an autopilot slower than
            # the mission's limits) must not pull it along
            resynced = self._q_ref is not None
            self.resyncs += int(resynced)
            # (as the state one tick before t_eff: this tick advances it to t_eff)
            self._q_ref, self._v_ref = q_i + (ahead - dt) * v_i, v_i.copy()
            self._history.clear()
            if t_eff - dt > world.t_s:  # the measurement is part of the seeded reference
                self._history.append((world.t_s, q_i.copy(), v_i.copy()))
            self._history.append((t_eff - dt, self._q_ref.copy(), self._v_ref.copy()))
            then = (q_i.copy(), v_i.copy())
        q_r, v_r = self._q_ref, self._v_ref
        q_then = then[0]
        leaderless = mode != "hold_point" and not self.is_leader and not leader_present
        if not leaderless:
            self._brake_point = None
        if mode == "hold_point" or leaderless:
            if leaderless:
                # no slot without the leader: stop where we are and wait for it
                if self._brake_point is None:
                    self._brake_point = q_i.copy()
                point = self._brake_point
            else:
                if self.hold_point is None:
                    self.hold_point = q_i.copy()
                point = self.hold_point
            k = self._k_hold
            u = -k * (q_r - point) - 2.0 * np.sqrt(k) * v_r
            u = saturate(u[None, :], p.a_max_m_s2)[0]
            f_a, f_r, f_f, f_e, goal = u, zero, zero, zero, point
            esc_active, axis, clearance = False, None, float("inf")
        else:
            base = self._law
            if mode == "assemble":
                base = self._assemble_params
            elif mode == "stop" and self.is_leader:
                base = self._stopping_params(q_i, v_i)
            params = self._with_balls(base, extra_balls)
            if mode == "stop" and not self.is_leader and leader_present:
                # the target where the leader is: the formation fades as at an arrival, every
                # follower holds its slot (with full spacing pulls on a standing leader the
                # followers hunted about their slots at 1 m/s on the PX4 emulator)
                params = dataclasses.replace(params, target_m=world.q_m[p.leader].copy())
            esc = self.escape
            if leader_axis is not None and not self.is_leader:
                esc = esc.with_leader_axis(p.leader, leader_axis[0], leader_axis[1])
            qs, vs = world.q_m.copy(), world.v_m_s.copy()
            qs[i], vs[i] = q_r, v_r
            out = control_step(params, qs, vs, world.t_s, esc, world.present, self.planner)
            if mode in ("go", "stop"):
                self.escape = out.escape
            u = out.u[i]
            f_a, f_r, f_f, f_e = (
                out.f_attract[i],
                out.f_repulse[i],
                out.f_formation[i],
                out.f_escape[i],
            )
            goal = out.goal_m[i]
            esc_active = bool(out.escape.active[i]) and mode in ("go", "stop")
            axis = out.escape.axis[i].copy() if esc_active else None
            clearance = float(out.clearance_m[i])
        # semi-implicit Euler of the reference: its acceleration is u within the autopilot's
        # acceleration limits, its velocity within the speed limits and the geofence, both
        # lowered by the governor on a late link
        self.governor = (
            max(GOVERNOR_MIN, min(1.0, GOVERNOR_DELAY_S / ahead)) if ahead > 0.0 else 1.0
        )
        a_cmd = self._shape(u) * self.governor
        v_new = self._limit(v_r + a_cmd * dt, q_r, self.governor)
        acc = (v_new - v_r) / dt if dt > 0 else a_cmd
        self._q_ref = q_r + v_new * dt
        self._v_ref = v_new
        if dt > 0.0:
            self._history.append((t_eff, self._q_ref.copy(), v_new.copy()))
            while len(self._history) > 2 and self._history[1][0] < t_eff - ahead - 1.0:
                self._history.popleft()
        # what the autopilot tracks: the reference velocity, corrected toward the reference
        # position, plus the reference acceleration as feed-forward. (An integral of the
        # position error against PX4's steady velocity deficit, 10-25 % below the setpoint in
        # SIH, was tried: with PX4's own lag it made a 15 s oscillation around the target.)
        lead = self._shaping.lead_s * np.array([acc[0], acc[1], 0.0])  # horizontal loop's
        # the position correction closes a loop through the link: a round trip longer than
        # DELAY_OK_S gets a proportionally softer gain, so the loop stays damped (k T const.;
        # at 0.6 s and k_pos 1 it rang with a 5 s period, 70-210 re-seeds per vehicle)
        k_pos = self._k_pos * min(1.0, DELAY_OK_S / ahead) if ahead > 0.0 else self._k_pos
        v_sp = self._limit(v_new + lead + k_pos * (q_then - q_i), q_i)
        return Setpoint(
            vel_m_s=v_sp,
            acc_m_s2=acc,
            u_m_s2=u,
            f_attract=f_a,
            f_repulse=f_r,
            f_formation=f_f,
            f_escape=f_e,
            escape_active=esc_active,
            escape_axis=axis,
            goal_m=goal,
            tracking_error_m=err,
            clearance_m=clearance,
            resynced=resynced,
            q_ref_m=q_r,
            v_ref_m_s=v_r,
            ref_ahead_s=ahead,
        )

    def _shape(self, u: FloatArray) -> FloatArray:
        """``u`` scaled as a whole (keeping its direction, DESIGN.md §3) until both its
        horizontal norm and its vertical part are within the limits."""
        sh = self._shaping
        h = float(np.hypot(u[0], u[1]))
        z = abs(float(u[2]))
        scale = min(1.0, sh.a_xy_m_s2 / h if h > 0 else 1.0, sh.a_z_m_s2 / z if z > 0 else 1.0)
        out: FloatArray = u * scale
        return out

    def _limit(self, v: FloatArray, q: FloatArray, scale: float = 1.0) -> FloatArray:
        p = self.p
        v = np.asarray(
            limit_velocity(
                v[None, :], p.v_max_m_s * scale, p.climb_m_s * scale, p.descent_m_s * scale
            )[0]
        )
        if self._fence is not None:
            lo, hi = self._fence
            a = p.a_max_m_s2
            out = v.copy()
            for k in range(3):
                room_hi = max(0.0, hi[k] - q[k])
                room_lo = max(0.0, q[k] - lo[k])
                out[k] = min(out[k], np.sqrt(2.0 * a * room_hi))
                out[k] = max(out[k], -np.sqrt(2.0 * a * room_lo))
            v = out
        return v
