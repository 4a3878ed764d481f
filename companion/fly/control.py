"""One vehicle's control step: world state -> IAPF core -> reference model -> setpoint (pure)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

import numpy as np

from companion.core.control import control_step
from companion.core.forces import limit_velocity, saturate
from companion.core.types import BoolArray, ControlParams, EscapeState, FloatArray

Mode = Literal["hold_point", "assemble", "go"]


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


@dataclass(frozen=True, slots=True)
class World:
    """Positions (N, 3) [m] and velocities (N, 3) [m/s] in mission ENU at time t_s, with the
    ``present`` (N,) mask: this vehicle plus the neighbours heard recently enough."""

    t_s: float
    q_m: FloatArray
    v_m_s: FloatArray
    present: BoolArray


class Controller:
    """The control law for vehicle ``index`` of the mission, with its reference model.

    The reference is a double integrator v_ref' = u seeded from the measured velocity; it is
    re-synced to the measurement when they differ by more than ``resync_m_s``. The setpoint is
    (v_ref, dv_ref/dt), within v_max / climb / descent / a_max and braking before the geofence.
    """

    def __init__(
        self,
        params: ControlParams,
        index: int,
        *,
        start_m: FloatArray,
        geofence: tuple[FloatArray, FloatArray] | None,
        resync_m_s: float = 1.5,
        hold_gain: float = 1.0,
    ) -> None:
        self.p = params
        self.i = index
        self.is_leader = index == params.leader
        self._assemble_params = dataclasses.replace(
            params, target_m=np.asarray(start_m, dtype=float)
        )
        self._fence = geofence
        self._resync = resync_m_s
        self._k_hold = hold_gain
        self.escape = EscapeState.initial(params.n)
        self._v_ref: FloatArray | None = None
        self._t_prev: float | None = None
        self.hold_point: FloatArray | None = None
        self.resyncs = 0

    def reset_reference(self) -> None:
        self._v_ref = None
        self._t_prev = None

    def step(
        self,
        world: World,
        mode: Mode,
        leader_axis: tuple[FloatArray, bool] | None = None,
    ) -> Setpoint:
        i, p = self.i, self.p
        q_i, v_i = world.q_m[i], world.v_m_s[i]
        dt = 0.0 if self._t_prev is None else max(0.0, world.t_s - self._t_prev)
        self._t_prev = world.t_s
        zero = np.zeros(3)
        leader_present = bool(world.present[p.leader])
        err = float("nan")
        if not self.is_leader and leader_present:
            slot = world.q_m[p.leader] + p.offsets_m[i]
            err = float(np.linalg.norm(q_i - slot))
        if mode == "hold_point" or (not self.is_leader and not leader_present):
            if self.hold_point is None:
                self.hold_point = q_i.copy()
            k = self._k_hold
            u = -k * (q_i - self.hold_point) - 2.0 * np.sqrt(k) * v_i
            u = saturate(u[None, :], p.a_max_m_s2)[0]
            f_a, f_r, f_f, f_e, goal = u, zero, zero, zero, self.hold_point
            esc_active, axis, clearance = False, None, float("inf")
        else:
            self.hold_point = None
            params = self._assemble_params if mode == "assemble" else p
            esc = self.escape
            if leader_axis is not None and not self.is_leader:
                esc = esc.with_leader_axis(p.leader, leader_axis[0], leader_axis[1])
            out = control_step(params, world.q_m, world.v_m_s, world.t_s, esc, world.present)
            if mode == "go":
                self.escape = out.escape
            u = out.u[i]
            f_a, f_r, f_f, f_e = (
                out.f_attract[i],
                out.f_repulse[i],
                out.f_formation[i],
                out.f_escape[i],
            )
            goal = out.goal_m[i]
            esc_active = bool(out.escape.active[i]) and mode == "go"
            axis = out.escape.axis[i].copy() if esc_active else None
            clearance = float(out.clearance_m[i])
        resynced = False
        if self._v_ref is None or float(np.linalg.norm(self._v_ref - v_i)) > self._resync:
            resynced = self._v_ref is not None
            self.resyncs += int(resynced)
            self._v_ref = v_i.copy()
        v_new = self._limit(self._v_ref + u * dt, q_i)
        acc = (v_new - self._v_ref) / dt if dt > 0 else u.copy()
        acc = saturate(acc[None, :], p.a_max_m_s2)[0]
        self._v_ref = v_new
        return Setpoint(
            vel_m_s=v_new,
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
        )

    def _limit(self, v: FloatArray, q: FloatArray) -> FloatArray:
        p = self.p
        v = limit_velocity(v[None, :], p.v_max_m_s, p.climb_m_s, p.descent_m_s)[0]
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
