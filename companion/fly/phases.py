"""The mission phase machine of one companion: pure, on vehicle time, no I/O.

connect -> healthy -> gate -> takeoff (or operator, with --no-arm) -> offboard -> wait_swarm
-> assemble -> ready -> go -> arrived -> hold | land -> done.
A failed phase ends in a defined outcome (hold in the air, land, or stay on the ground),
never in silence. Start-up is all or nothing: nobody arms before the gate opens (every vehicle
of the mission online on the bus, healthy, flying the same mission), and once one vehicle
fails its start-up the others do not arm, or land if they are already in the air; swarm commands abort, land and rtl end the mission the same way. The swarm
command hold pauses a flying vehicle in the autopilot's hold (phase paused) until resume takes
it back (offboard again, then the phase it left) or land / rtl / abort end it. A vehicle flying
the formation law when hold, land or abort comes first stops under that law (its neighbours and
the obstacles still pushing it off) and only then hands over to the autopilot: each autopilot
brakes on its own from its own speed, so vehicles that were closing would go on closing.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import Literal

from companion.core.types import ASSEMBLE_TIMEOUT_S


class Phase(StrEnum):
    CONNECT = "connect"
    HEALTHY = "healthy"  # waiting for GPS, home, pre-arm checks
    GATE = "gate"  # healthy; waiting for every vehicle online, healthy, on the same mission
    TAKEOFF = "takeoff"  # arm + take off to the start altitude
    OPERATOR = "operator"  # --no-arm: wait for a pilot to arm and take off
    OFFBOARD = "offboard"  # stream hold setpoints, then switch to OFFBOARD / GUIDED
    WAIT_SWARM = "wait_swarm"  # every vehicle of the mission ready
    ASSEMBLE = "assemble"  # followers fly to their slots, the leader holds its start
    READY = "ready"  # in formation, waiting for the leader's go
    GO = "go"  # the leader flies to the target
    ARRIVED = "arrived"
    HOLD = "hold"  # autopilot hold (PX4 AUTO.LOITER / ArduCopter BRAKE)
    PAUSED = "paused"  # autopilot hold on a swarm command, waiting for resume
    LAND = "land"
    RTL = "rtl"  # autopilot return to launch (PX4 AUTO.RTL / ArduCopter RTL)
    DONE = "done"
    FAILED = "failed"  # ended without a vehicle action (e.g. never left the ground)


FLYING_PHASES = frozenset({Phase.OFFBOARD, Phase.WAIT_SWARM, Phase.ASSEMBLE, Phase.READY, Phase.GO})
# Phases in which the companion streams setpoints.
SWARM_READY_PHASES = frozenset(
    {Phase.WAIT_SWARM, Phase.ASSEMBLE, Phase.READY, Phase.GO, Phase.ARRIVED}
)

Action = Literal["arm_takeoff", "enter_offboard", "hold", "land", "rtl"]
SwarmCommand = Literal["abort", "hold", "land", "rtl", "resume"]  # = swarm.codec.Command
# where the swarm command hold pauses (and resume returns); elsewhere it ends the mission
PAUSABLE_PHASES = FLYING_PHASES
# where the companion flies the formation law (not a hold point): a hold or land stops first
LAW_PHASES = frozenset({Phase.ASSEMBLE, Phase.READY, Phase.GO})
# start-up: a vehicle of the mission failing in these ends the others' start-up too
STARTUP_PHASES = frozenset(
    {Phase.HEALTHY, Phase.GATE, Phase.TAKEOFF, Phase.OFFBOARD, Phase.WAIT_SWARM}
)


@dataclass(frozen=True, slots=True)
class Timeouts:
    """Phase deadlines on vehicle time [s]."""

    connect_s: float = 30.0
    healthy_s: float = 60.0
    gate_s: float = 60.0  # healthy, waiting for the rest of the swarm before arming
    takeoff_s: float = 60.0
    operator_s: float = 600.0
    offboard_s: float = 15.0
    swarm_s: float = 60.0
    assemble_s: float = ASSEMBLE_TIMEOUT_S
    go_s: float = 300.0
    land_s: float = 120.0
    rtl_s: float = 600.0  # return, descent and landing
    paused_s: float = 600.0  # a pause longer than this ends the mission in the hold
    arrived_linger_s: float = 1.0  # stay "arrived" (in place) this long before hold/land
    offboard_stream_s: float = 1.2  # setpoints streamed before asking for OFFBOARD (PX4 wants ~1 s)
    stop_s: float = 10.0  # stopping under the law before a hold / land: at most this long


@dataclass(frozen=True, slots=True)
class Observation:
    """What the runtime knows at vehicle time ``t_s``."""

    t_s: float
    connected: bool = False
    healthy: bool = False
    armed: bool = False
    at_altitude: bool = False
    offboard_mode: bool = False
    streaming_since_s: float | None = None
    swarm_ready: bool = False  # every vehicle online and at least in wait_swarm
    in_slot: bool = False  # follower: within slot tolerance; leader: at its start
    followers_ready: bool = False  # leader: every present follower reports ready
    leader_phase: str | None = None  # follower: the leader's last published phase
    leader_lost: bool = False
    leader_success: bool = False  # follower: the leader reported the mission a success
    stalled: bool = False  # leader: no progress to the target for sim.stall_stop_s
    arrived: bool = False  # leader: the core's arrived test holds
    landed: bool = False
    stopped: bool = False  # slow (within the arrival speed) for a moment: safe to hand over
    preflight_error: str | None = None  # why this vehicle must not arm (far from its start...)
    gate_open: bool = False  # bus up; every vehicle of the mission online, healthy, same mission
    gate_waiting: str = ""  # what the closed gate waits for ("F2 offline"), for the timeout
    # why the swarm's start-up is over (a mission digest mismatch, a vehicle that failed its
    # start-up): nobody arms, whoever is in the air lands
    start_refused: str | None = None
    command: SwarmCommand | None = None
    command_to_all: bool = True  # the command is for every vehicle (not this one alone)
    action_done: Action | None = None
    action_failed: tuple[Action, str] | None = None


@dataclass(slots=True)
class PhaseMachine:
    """Decides the next phase and the vehicle action to start; ``update`` is the only entry.

    ``outcome`` is set once the mission is over: "success", or a one-line reason.
    """

    is_leader: bool
    on_arrival: Literal["hold", "land"]
    no_arm: bool = False
    timeouts: Timeouts = field(default_factory=Timeouts)
    phase: Phase = Phase.CONNECT
    since_s: float | None = None
    outcome: str | None = None
    success: bool = False
    pending: Action | None = None
    resume_to: Phase | None = None  # paused: the phase a resume returns to (after offboard)
    # stopping under the formation law (the runtime's "stop" mode) before this action starts
    stopping: Action | None = None
    history: list[tuple[float, Phase, str]] = field(default_factory=list)

    def _to(self, phase: Phase, t_s: float, why: str = "") -> None:
        self.phase = phase
        self.since_s = t_s
        self.history.append((t_s, phase, why))

    def _act(self, action: Action) -> Action:
        self.pending = action
        return action

    def _stop_then(self, action: Action) -> Action | None:
        """Stop under the law first; ``action`` starts once stopped (or after stop_s): none
        to start now."""
        self.stopping = action
        return None

    def _fail(
        self, obs: Observation, why: str, airborne: bool, then: Literal["hold", "land"] = "hold"
    ) -> Action | None:
        """End the mission unsuccessfully: ``then`` in the air, nothing on the ground."""
        self.outcome = why
        self.success = False
        if not airborne:
            self._to(Phase.FAILED, obs.t_s, why)
            return None
        self._to(Phase.LAND if then == "land" else Phase.HOLD, obs.t_s, why)
        return self._act(then)

    def _gate(self, obs: Observation) -> Action | None:
        """The arming gate: arm and take off once it is open, else wait in the gate."""
        if not obs.gate_open:
            return None
        self._to(Phase.TAKEOFF, obs.t_s, "every vehicle online, healthy, same mission")
        return self._act("arm_takeoff")

    @property
    def finished(self) -> bool:
        return self.phase in (Phase.DONE, Phase.FAILED)

    def _on_command(self, obs: Observation, cmd: SwarmCommand) -> tuple[bool, Action | None]:
        """A swarm command: (whether it applied here, the action to start).

        hold pauses a flying vehicle (resume returns it); a resume that finds nothing paused,
        a hold of a paused vehicle and anything but land during rtl are ignored.
        """
        p = self.phase
        if cmd == "resume":
            if p is not Phase.PAUSED or self.pending is not None:
                return False, None
            self.stopping = None  # still stopping: it never left offboard, goes straight back
            self._to(Phase.OFFBOARD, obs.t_s, "swarm command resume")
            return True, None  # the OFFBOARD phase streams, then asks for the mode
        if p is Phase.PAUSED and cmd == "hold":
            return False, None
        if p is Phase.RTL and cmd != "land":
            return False, None
        # under the law (not holding a point): stop first, then the autopilot's action. A
        # follower told alone hands over at once: the others fly on, its slot with them, and
        # they avoid it under the law
        under_law = self.stopping is not None or (
            p in LAW_PHASES
            and self.pending is None
            and flying_ok(obs)
            and (obs.command_to_all or self.is_leader)
        )
        if cmd == "hold" and p in PAUSABLE_PHASES:
            self.resume_to = Phase.WAIT_SWARM if p is Phase.OFFBOARD else p
            self._to(Phase.PAUSED, obs.t_s, "swarm command hold")
            return True, self._stop_then("hold") if under_law else self._act("hold")
        self.resume_to = None
        if cmd in ("land", "abort") and under_law:
            self.outcome, self.success = f"swarm command {cmd}", False
            self._to(Phase.LAND, obs.t_s, f"swarm command {cmd}")
            return True, self._stop_then("land")
        self.stopping = None
        airborne = obs.armed and p not in (Phase.CONNECT, Phase.HEALTHY, Phase.GATE)
        if cmd == "rtl" and airborne:
            self.outcome, self.success = "swarm command rtl", False
            self._to(Phase.RTL, obs.t_s, "swarm command rtl")
            return True, self._act("rtl")
        then: Literal["hold", "land"] = "hold" if cmd == "hold" else "land"
        return True, self._fail(obs, f"swarm command {cmd}", airborne, then)

    def update(self, obs: Observation) -> Action | None:
        """Advance on ``obs``; return the vehicle action to start now (at most one)."""
        if self.since_s is None:
            self.since_s = obs.t_s
        if obs.action_done is not None and obs.action_done == self.pending:
            self.pending = None
        if obs.action_failed is not None:
            action, why = obs.action_failed
            self.pending = None
            if action in ("hold", "land", "rtl"):
                self.outcome = self.outcome or f"{action} failed: {why}"
                self._to(Phase.FAILED, obs.t_s, f"{action} failed: {why}")
                return None
            airborne = obs.armed and self.phase != Phase.HEALTHY and action != "arm_takeoff"
            if action == "arm_takeoff" and obs.armed:
                return self._fail(obs, f"takeoff failed: {why}", True, "land")
            # a start-up that fails in the air lands (a resumed vehicle holds where it was)
            startup = self.phase in STARTUP_PHASES and self.resume_to is None
            return self._fail(
                obs, f"{action} failed: {why}", airborne, "land" if startup else "hold"
            )
        if self.finished:
            return None
        age = obs.t_s - self.since_s
        if self.stopping is not None and self.phase in (Phase.PAUSED, Phase.LAND):
            if obs.stopped or age > self.timeouts.stop_s or not flying_ok(obs):
                action, self.stopping = self.stopping, None
                self.since_s = obs.t_s  # the phase's own deadline runs from the handover
                return self._act(action)
            if obs.command is None:
                return None
        flying = self.phase in FLYING_PHASES
        if obs.command is not None and self.phase not in (Phase.HOLD, Phase.LAND):
            handled, started = self._on_command(obs, obs.command)
            if handled:
                return started
        if (
            obs.start_refused is not None
            and self.phase in STARTUP_PHASES
            and self.resume_to is None
        ):
            # an arming still under way counts as airborne: the landing supersedes it
            airborne = (obs.armed or self.pending == "arm_takeoff") and self.phase not in (
                Phase.HEALTHY,
                Phase.GATE,
            )
            return self._fail(obs, f"refused to start: {obs.start_refused}", airborne, "land")
        if flying and not self.is_leader:
            if obs.leader_success and self.phase is Phase.GO:
                self._to(Phase.ARRIVED, obs.t_s, "leader arrived")
                self.success = True
                self.outcome = "success"
                return None
            elif obs.leader_lost:
                return self._fail(obs, "leader lost: holding", True)
            elif obs.leader_phase in ("hold", "land", "failed", "rtl"):
                then: Literal["hold", "land"] = "land" if obs.leader_phase == "land" else "hold"
                return self._fail(obs, f"leader ended the mission ({obs.leader_phase})", True, then)
        p = self.phase
        t = self.timeouts
        if p is Phase.CONNECT:
            if obs.connected:
                self._to(Phase.HEALTHY, obs.t_s)
            elif age > t.connect_s:
                return self._fail(obs, "no usable telemetry from the autopilot", False)
        elif p is Phase.HEALTHY:
            if obs.preflight_error is not None:
                return self._fail(obs, f"refused to start: {obs.preflight_error}", False)
            if obs.healthy:
                if self.no_arm:
                    self._to(Phase.OPERATOR, obs.t_s)
                else:
                    self._to(Phase.GATE, obs.t_s)
                    return self._gate(obs)
            elif age > t.healthy_s:
                return self._fail(obs, "vehicle not healthy (GPS, home, pre-arm)", False)
        elif p is Phase.GATE:
            if obs.preflight_error is not None:
                return self._fail(obs, f"refused to start: {obs.preflight_error}", False)
            if not obs.healthy:
                self._to(Phase.HEALTHY, obs.t_s, "no longer healthy")
            elif age > t.gate_s and not obs.gate_open:
                waiting = f": {obs.gate_waiting}" if obs.gate_waiting else ""
                return self._fail(obs, f"swarm not ready to arm in time{waiting}", False)
            else:
                return self._gate(obs)
        elif p is Phase.TAKEOFF:
            if obs.at_altitude and self.pending is None:
                self._to(Phase.OFFBOARD, obs.t_s)
            elif age > t.takeoff_s:
                return self._fail(obs, "start altitude not reached", obs.armed, "land")
        elif p is Phase.OPERATOR:
            if obs.armed and obs.at_altitude:
                self._to(Phase.OFFBOARD, obs.t_s, "operator took off")
            elif age > t.operator_s:
                return self._fail(obs, "operator did not take off", obs.armed)
        elif p is Phase.OFFBOARD:
            if obs.offboard_mode and self.pending is None:
                back, self.resume_to = self.resume_to, None
                self._to(back or Phase.WAIT_SWARM, obs.t_s, "resumed" if back else "")
            elif (
                self.pending is None
                and obs.streaming_since_s is not None
                and obs.t_s - obs.streaming_since_s >= t.offboard_stream_s
            ):
                return self._act("enter_offboard")
            elif age > t.offboard_s:
                # start-up failed in the air: land (a resumed vehicle holds where it was)
                after: Literal["hold", "land"] = "hold" if self.resume_to else "land"
                return self._fail(obs, "offboard mode not entered", True, after)
        elif p is Phase.WAIT_SWARM:
            if obs.swarm_ready:
                self._to(Phase.ASSEMBLE, obs.t_s)
            elif age > t.swarm_s:
                return self._fail(obs, "swarm not ready in time", True, "land")
        elif p in (Phase.ASSEMBLE, Phase.READY):
            if not flying_ok(obs):
                return self._fail(obs, "left offboard mode", True)
            if self.is_leader:
                if obs.in_slot and obs.followers_ready:
                    self._to(Phase.GO, obs.t_s, "formation assembled")
            else:
                if obs.leader_phase in ("go", "arrived"):
                    self._to(Phase.GO, obs.t_s, "leader go")
                elif p is Phase.ASSEMBLE and obs.in_slot:
                    self._to(Phase.READY, obs.t_s)
            if self.phase in (Phase.ASSEMBLE, Phase.READY) and age > t.assemble_s:
                return self._fail(obs, "formation not assembled in time", True)
        elif p is Phase.GO:
            if not flying_ok(obs):
                return self._fail(obs, "left offboard mode", True)
            done = obs.arrived if self.is_leader else obs.leader_phase == "arrived"
            if self.is_leader and obs.stalled:
                return self._fail(obs, "stalled: no progress to the target", True)
            if done:
                self._to(Phase.ARRIVED, obs.t_s)
                self.success = True
                self.outcome = "success"
            elif age > t.go_s:
                return self._fail(obs, "target not reached in time", True)
        elif p is Phase.ARRIVED:
            if age < t.arrived_linger_s:
                # the leader: let the followers hear "arrived" before it moves on; everyone:
                # hold the place a moment longer, so a verdict on the logs or the bus (the
                # same settle window on samples a message apart) sees the arrival too
                return None
            if self.on_arrival == "land":
                self._to(Phase.LAND, obs.t_s)
                return self._act("land")
            self._to(Phase.HOLD, obs.t_s)
            return self._act("hold")
        elif p is Phase.HOLD:
            if self.pending is None:
                self._to(Phase.DONE, obs.t_s)
        elif p is Phase.PAUSED:
            if age > t.paused_s and self.pending is None:
                self.resume_to = None
                self.outcome = "paused too long: left in the autopilot's hold"
                self._to(Phase.DONE, obs.t_s, self.outcome)
        elif p is Phase.RTL:
            if self.pending is None and obs.landed:
                self._to(Phase.DONE, obs.t_s)
            elif age > t.rtl_s:
                self.outcome = "return to launch not confirmed"
                self._to(Phase.FAILED, obs.t_s, self.outcome)
        elif p is Phase.LAND:
            if self.pending is None and obs.landed:
                self._to(Phase.DONE, obs.t_s)
            elif age > t.land_s:
                self.outcome = "landing not confirmed"
                self.success = False
                self._to(Phase.FAILED, obs.t_s, "landing not confirmed")
        return None


def flying_ok(obs: Observation) -> bool:
    """Still under our control: armed and in the setpoint-following mode."""
    return obs.armed and obs.offboard_mode
