"""The IAPF control core: pure numpy, no I/O, no asyncio, no wall clock, no global RNG.

Public API:
    control_params(mission, *, escape=None) -> ControlParams
    control_step(params, q, v, t_s, escape_state, present=None) -> ControlOutput
    advance(params, q, v, u, dt_s) -> (q, v)          semi-implicit Euler with velocity limits
    goals(params, q, present=None) -> (N, 3)         target (leader) / slots (followers)
    arrival(params, q, v, present=None) -> Arrival   the one arrival rule (companion.core.arrival)
    arrived(params, q, v, present=None) -> bool      its verdict at one sample
    SettleWindow(params, settle_s, rows=None).add(t, arrival, v) -> (K,)   in place over time
    leader_arrived(params, q, v, present=None) -> bool   its leader half
    slot_status(params, q, v, present=None) -> (in_slot (N,), obstructed (N,))   its follower half
    tracking_errors(params, q) -> (N,)
    energy(params, q, v, goal=None, present=None) -> float   eq. 18
    energy_series(params, q, v), tracking_error_series(params, q)   the same along (T, N, 3)
    EscapeState.initial(n), EscapeState.with_leader_axis(leader, axis, active)
    simulate(mission, *, escape=None) -> SimResult   (companion.core.simulator)

A companion that knows only some vehicles passes ``present`` (absent rows are ignored, may be
NaN) and injects the leader's latched axis heard on the bus with
``escape.with_leader_axis(leader, axis, active)`` before each call.
"""

from companion.core.arrival import Arrival, SettleWindow, arrival
from companion.core.control import (
    advance,
    arrived,
    control_step,
    energy,
    energy_series,
    goals,
    leader_arrived,
    slot_status,
    tracking_error_series,
    tracking_errors,
)
from companion.core.params import control_params
from companion.core.types import ControlOutput, ControlParams, EscapeParams, EscapeState

__all__ = [
    "Arrival",
    "SettleWindow",
    "ControlOutput",
    "ControlParams",
    "EscapeParams",
    "EscapeState",
    "advance",
    "arrival",
    "arrived",
    "control_params",
    "control_step",
    "energy",
    "energy_series",
    "goals",
    "leader_arrived",
    "slot_status",
    "tracking_error_series",
    "tracking_errors",
]
