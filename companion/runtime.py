"""The one place that wires a vehicle link, the swarm bus, the phase machine and the control loop."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import time
from collections import deque
from collections.abc import AsyncIterator, Callable
from contextlib import AbstractAsyncContextManager
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from companion.core.neighbourhood import listen_radius_m
from companion.core.params import control_params
from companion.errors import (
    CommandRejected,
    PeerError,
    ResourceFailed,
    UsageError,
    WaitTimeout,
)
from companion.fly.clocks import ClockOffsets
from companion.fly.control import (
    GUIDE_WAIT_LOCKSTEP_S,
    GUIDE_WAIT_S,
    Balls,
    Controller,
    Mode,
    Setpoint,
    Shaping,
    World,
    ground_floor,
)
from companion.fly.drag import DragEstimator
from companion.fly.frames import VehicleFrame, geodetic_to_mission
from companion.fly.log import VehicleLog
from companion.fly.phases import (
    LAW_PHASES,
    STARTUP_PHASES,
    Action,
    Observation,
    Phase,
    PhaseMachine,
    Timeouts,
)
from companion.fly.swarm_view import SwarmView, extrapolate
from companion.fly.velocity import VelocityConsistency
from companion.mavlink import tlog
from companion.mavlink.api import VehicleLink
from companion.mavlink.fence import upload_fence
from companion.mavlink.limits import AutopilotLimits, raise_limits, read_limits
from companion.mavlink.param_journal import ParamJournal
from companion.mavlink.types import GeoPoint, Kinematics
from companion.mavlink.url import parse_link_url
from companion.mission import Mission, load_mission
from companion.mission.digest import mission_digest
from companion.security.config import BrokerOptions, SecurityOptions, bus_auth
from companion.swarm.bus import BusTransport, SwarmBus
from companion.swarm.codec import MAX_CLOCKS, MAX_DELAY_S, StateMsg, StatusMsg
from companion.swarm.topics import Topics

log = logging.getLogger(__name__)

MAX_AHEAD_S = 1.0  # a longer command delay is not predicted over (the governor slows down)
STOPPED_S = 0.5  # slow this long [vehicle s]: a stop under the law hands over to the autopilot

LinkKind = Literal["pymavlink", "mavsdk"]
TLOG = "mavlink.tlog"  # in --log: both directions of the autopilot link (companion.mavlink.tlog)
LATENCY_BIN_MS = 0.1
LATENCY_BINS = 20_000  # the last bin holds everything above 2 s
BARRIER_MIN_S = 0.05  # the lockstep step barrier's shortest bound [wall s]
# refusals that mean "not yet" (MAV_RESULT, and MAVSDK's names for it)
_TRY_AGAIN = frozenset({"MAV_RESULT_TEMPORARILY_REJECTED", "BUSY", "COMMAND_DENIED"})


@dataclass(frozen=True, slots=True)
class CompanionConfig:
    """Everything `iapf companion` is told on its command line."""

    mission_path: Path
    vehicle_id: str
    connect: str
    broker: str
    link: LinkKind = "pymavlink"
    no_arm: bool = False
    log_dir: Path | None = None
    gcs: str | None = None  # udpout://HOST:PORT: the autopilot's MAVLink forwarded there
    rate_hz: float = 25.0
    state_hz: float = 10.0
    telemetry_hz: float | None = None  # LOCAL_POSITION_NED rate; None: the control rate
    escape: Literal["none", "rotating"] | None = None
    stop_action: Literal["hold", "land"] = "hold"
    swarm_timeout_s: float = 60.0
    neighbour_max_age_s: float = 1.0
    connect_timeout_s: float = 90.0  # ArduCopter sends positions ~40 s after boot
    raise_limits: bool = False  # configure the autopilot's speed/accel limits for the mission
    arm_retry_s: float = 20.0  # an arming refusal that says "not yet" is retried this long
    lost_grace_s: float = 2.0  # offline this long (vehicle time) before a vehicle counts as lost
    # a silent vehicle stays an obstacle where its autopilot takes it without setpoints
    # (fly/lost.py), a ball that grows with the state's age
    lost_growth_m_s: float = 0.2
    lost_radius_max_m: float = 10.0
    # PX4: the vehicle's drag, measured in flight, sent as acceleration feed-forward
    # (fly/drag.py, Shaping.drag_ff)
    drag_feedforward: bool = True
    signing_key_path: Path | None = None  # MAVLink 2 signing with the autopilot
    provision_signing: bool = False  # send the key over SETUP_SIGNING first
    security: SecurityOptions = SecurityOptions(insecure=True)
    broker_options: BrokerOptions = BrokerOptions()
    # a state may be stamped this far past what its sender's measured clock offset predicts
    future_slack_s: float = 2.0
    # lockstep with an emulator (docs/emulator.md): answer every telemetry step, and exchange
    # each step's states with the neighbours before computing it (waiting this many wall s)
    lockstep: bool = False
    lockstep_wait_s: float = 1.0


@contextlib.asynccontextmanager
async def _lockstep_member(link: VehicleLink, lockstep: bool) -> AsyncIterator[None]:
    """In lockstep, say goodbye to the emulator on the way out (``leave_lockstep``): it stops
    waiting for this vehicle at once instead of after its wall-clock bound, which would stall
    every other vehicle of the run."""
    try:
        yield
    finally:
        if lockstep:
            link.leave_lockstep()


@contextlib.asynccontextmanager
async def open_link(cfg: CompanionConfig, name: str) -> AsyncIterator[VehicleLink]:
    url = parse_link_url(cfg.connect)
    key = None
    if cfg.signing_key_path is not None:
        from companion.mavlink.signing import load_key

        key = load_key(cfg.signing_key_path)
    if cfg.link == "mavsdk":
        from companion.mavlink.mavsdk_link import MavsdkLink

        if key is not None:
            raise UsageError("--signing-key: not available with --link mavsdk (use pymavlink)")

        async with MavsdkLink(
            url, name=name, telemetry_hz=cfg.telemetry_hz or cfg.rate_hz
        ) as mlink:
            await mlink.wait_connected(cfg.connect_timeout_s)
            yield mlink
    else:
        from companion.mavlink.link import MavlinkLink

        async with MavlinkLink(
            url,
            name=name,
            telemetry_hz=cfg.telemetry_hz or cfg.rate_hz,
            signing_key=None if cfg.provision_signing else key,
            provision_signing_key=key if cfg.provision_signing else None,
            vehicle_clock=cfg.lockstep,  # simulated time: its waits are in it too
        ) as plink:
            await plink.wait_connected(cfg.connect_timeout_s)
            yield plink


def finite_kinematics(kin: Kinematics) -> bool:
    """Whether a telemetry sample's time, position and velocity are all finite numbers."""
    return math.isfinite(kin.time_boot_s) and all(
        math.isfinite(x) for x in (*kin.pos_ned_m, *kin.vel_ned_m_s)
    )


#: Opens the vehicle link a companion flies through (``open_link``, or a fake's).
LinkOpener = Callable[[CompanionConfig, str], AbstractAsyncContextManager[VehicleLink]]


class Companion:
    """One vehicle of the swarm: run() flies the mission and returns the exit status.

    What it talks to can be injected, for a companion run in-process (companion.testing):
    ``open_link(cfg, vehicle_id)`` opens the vehicle link (default: the autopilot at
    ``cfg.connect``), ``bus_transport`` connects the swarm bus (default: MQTT to
    ``cfg.broker``), and ``clock`` is the wall clock in seconds that the rules which also run
    on wall time read (the lost grace, the log's part timer, latencies: default
    ``time.perf_counter``, which the real links stamp their samples with). Everything else
    runs on the vehicle's clock and on the event loop's (its deadlines and sleeps).
    """

    def __init__(
        self,
        cfg: CompanionConfig,
        mission: Mission | None = None,
        *,
        open_link: LinkOpener = open_link,
        bus_transport: BusTransport | None = None,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.cfg = cfg
        self._open_link = open_link
        self._bus_transport = bus_transport
        self.mission = mission or load_mission(cfg.mission_path)
        ids = self.mission.vehicle_ids
        if cfg.vehicle_id not in ids:
            raise UsageError(
                f"--vehicle {cfg.vehicle_id!r}: not in mission {self.mission.name!r} "
                f"(expected one of {', '.join(ids)})"
            )
        parse_link_url(cfg.connect)  # bad URLs are usage errors before anything starts
        self.broker = cfg.broker_options.parse(cfg.broker)
        self.auth = bus_auth(cfg.security, cfg.vehicle_id, ids)
        self._swarm_now: float | None = None  # our swarm clock at the last tick, once on UNIX
        self.id = cfg.vehicle_id
        self.ids = ids
        self.index = ids.index(cfg.vehicle_id)
        self.params = control_params(self.mission, escape=cfg.escape)
        self.leader = self.params.leader
        self.is_leader = self.index == self.leader
        self.start_m = np.asarray(self.mission.vehicles[self.index].start_m, dtype=float)
        leader_start = np.asarray(self.mission.vehicles[self.leader].start_m, dtype=float)
        fence = self.mission.limits.geofence
        self._leader_start = leader_start
        self._fence = (
            ground_floor(self.params, [float(v.start_m[2]) for v in self.mission.vehicles])
            if fence is None
            else (np.asarray(fence.min_m, dtype=float), np.asarray(fence.max_m, dtype=float))
        )
        self.controller = self._make_controller()
        neigh = {ids[j] for j in np.flatnonzero(self.params.adjacency[self.index])}
        self.sources = neigh | {ids[self.leader]}
        sim = self.mission.sim
        self.machine = PhaseMachine(
            is_leader=self.is_leader,
            on_arrival=self.mission.on_arrival,
            no_arm=cfg.no_arm,
            timeouts=Timeouts(
                gate_s=cfg.swarm_timeout_s, swarm_s=cfg.swarm_timeout_s, go_s=sim.t_max_s
            ),
        )
        self.digest = mission_digest(self.mission)  # in every status: the arming gate
        self._origin = GeoPoint(
            self.mission.origin.lat_deg, self.mission.origin.lon_deg, self.mission.origin.alt_m
        )
        self._frame: VehicleFrame | None = None
        self._action_done: Action | None = None
        self._action_task: asyncio.Task[None] | None = None  # the vehicle action running
        self._action_failed: tuple[Action, str] | None = None
        self._streaming_since: float | None = None
        self._next_tick: float | None = None
        # a sample this close before the tick is taken for it (telemetry timestamps jitter)
        self._tick_slack_s = 0.25 / cfg.rate_hz
        self._last_pub = -1e18
        self._status_t = -1e18
        self._ground_z: float | None = None  # its estimate's height while disarmed (mission)
        self._slow_since: float | None = None  # vehicle time since when it is slow (stopped)
        # Ctrl-C / SIGTERM while flying the law: "requested" by the signal, "applied" once the
        # next tick turned it into a hold (or land) under the law (interrupt())
        self._interrupt: Literal["requested", "applied"] | None = None
        self._clock_report: tuple[tuple[str, float], ...] = ()  # StatusMsg.clocks, 1 Hz
        self._clock_statuses: dict[str, StatusMsg] = {}  # the statuses whose clocks we took
        self._seq = 0
        self._wall = clock
        self._t_wall0 = clock()
        # telemetry-to-setpoint latency: a fixed histogram (0.1 ms bins up to 2 s), so memory
        # stays flat however long the flight
        self.latency_hist = np.zeros(LATENCY_BINS + 1, dtype=np.int64)
        self.overruns = 0
        self.ticks = 0
        self.last_setpoint_enu: tuple[np.ndarray, np.ndarray] | None = None
        self.tol = self.mission.tolerances
        self._ff_gain_xy = 1.0
        self._drag_ff = False
        self.drag = DragEstimator()
        self.velocity = VelocityConsistency()
        self._bias_logged = np.zeros(3)
        self._drag_logged = 0.0
        self._ahead_logged = 0.0
        self.clocks = ClockOffsets()
        # the swarm-level bookkeeping and rules (lost vehicles, the leader, arrival), pure
        self.view = SwarmView(
            self.mission,
            self.id,
            digest=self.digest,
            sources=self.sources,
            clocks=self.clocks,
            lost_grace_s=cfg.lost_grace_s,
            neighbour_max_age_s=cfg.neighbour_max_age_s,
            lost_growth_m_s=cfg.lost_growth_m_s,
            lost_radius_max_m=cfg.lost_radius_max_m,
        )
        # lockstep: the reference at the next tick (q_ref, v_ref) and the time of this one
        self._ref_next: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._tick_t: float | None = None
        self.lockstep_late = 0  # steps computed without every in-step neighbour's state
        # wall seconds the step barrier took when every neighbour's state came (its bound)
        self._barrier_waits: deque[float] = deque(maxlen=200)
        self.nonfinite_telemetry = 0  # LOCAL_POSITION_NED samples dropped (NaN/inf)
        self.nonfinite_setpoints = 0  # setpoints not sent (NaN/inf)
        self.last_sp: Setpoint | None = None

    def _make_controller(self, shaping: Shaping | None = None) -> Controller:
        return Controller(
            self.params,
            self.index,
            start_m=self._leader_start,
            geofence=self._fence,
            shaping=shaping,
            guide_wait_s=GUIDE_WAIT_LOCKSTEP_S if self.cfg.lockstep else GUIDE_WAIT_S,
        )

    async def _adopt_limits(self, link: VehicleLink) -> None:
        """Fly within the autopilot's own limits too: a reference the vehicle cannot follow
        would run away from it. With ``raise_limits`` the autopilot is first configured for the
        mission (a limit below the mission's is raised to it; none is ever lowered)."""
        lim = self.mission.limits
        if self.cfg.raise_limits:
            want = AutopilotLimits(lim.v_max_m_s, lim.climb_m_s, lim.descent_m_s, lim.a_max_m_s2)
            ap = await raise_limits(link, want, self.journal)
        else:
            ap = await read_limits(link)

        def tighter(mission_value: float, autopilot_value: float | None) -> float:
            return mission_value if autopilot_value is None else min(mission_value, autopilot_value)

        p = self.params
        eff = dataclasses.replace(
            p,
            v_max_m_s=tighter(p.v_max_m_s, ap.v_xy_m_s),
            climb_m_s=tighter(p.climb_m_s, ap.climb_m_s),
            descent_m_s=tighter(p.descent_m_s, ap.descent_m_s),
            a_max_m_s2=tighter(p.a_max_m_s2, ap.a_xy_m_s2),
        )
        self.vlog.event(
            None,
            "limits",
            autopilot=dataclasses.asdict(ap),
            effective={
                "v_max_m_s": eff.v_max_m_s,
                "climb_m_s": eff.climb_m_s,
                "descent_m_s": eff.descent_m_s,
                "a_max_m_s2": eff.a_max_m_s2,
            },
        )
        # the reference stays within the accelerations the autopilot's position controller
        # follows (horizontal and vertical)
        shaping = Shaping(
            a_xy_m_s2=eff.a_max_m_s2,
            a_z_m_s2=tighter(eff.a_max_m_s2, ap.a_z_m_s2),
            ff_gain_xy=1.0 + (ap.vel_d_acc_xy or 0.0),
            lead_s=(1.0 + (ap.vel_d_acc_xy or 0.0)) / ap.vel_p_acc_xy if ap.vel_p_acc_xy else 0.0,
            drag_ff=self.cfg.drag_feedforward and self.link.flavour.name == "px4",
        )
        self.vlog.event(None, "shaping", **dataclasses.asdict(shaping))
        self._ff_gain_xy = shaping.ff_gain_xy
        self._drag_ff = shaping.drag_ff
        if eff != p:
            log.warning(
                "%s: the autopilot's limits are tighter than the mission's: flying with "
                "v_max %.2f m/s, climb %.2f, descent %.2f, a_max %.2f m/s^2",
                self.id, eff.v_max_m_s, eff.climb_m_s, eff.descent_m_s, eff.a_max_m_s2,
            )  # fmt: skip
            self.params = eff
        self.controller = self._make_controller(shaping)

    async def _upload_fence(self, link: VehicleLink) -> None:
        """The mission's geofence as the autopilot's own (companion.mavlink.fence): the box's
        polygon and the cylinder around this vehicle's start; a refusal is logged and flown
        without (the clamp stays)."""
        fence = self.mission.limits.geofence
        if fence is None:
            return
        home = (float(self.start_m[0]), float(self.start_m[1]), 0.0)
        try:
            up = await upload_fence(link, fence, home, self.tol.start_m, self.journal,
                                    origin=self.mission.origin)  # fmt: skip
        except (CommandRejected, WaitTimeout) as exc:
            log.error("%s: geofence not uploaded: %s", self.id, exc)
            self.vlog.event(None, "fence_failed", error=str(exc))
            return
        self.vlog.event(None, "fence", action=fence.breach_action, params=up.params,
                        polygon=up.polygon_deg, no_polygon=up.no_polygon,
                        verified=up.verified)  # fmt: skip

    # -- the top ---------------------------------------------------------------------------

    async def run(self) -> int:
        cfg = self.cfg
        folder = cfg.log_dir
        with VehicleLog(folder, self.id, wall=self._wall) as vlog:
            self.vlog = vlog
            self.journal = ParamJournal(self.id, on_event=vlog.event)
            vlog.event(None, "start", mission=self.mission.name, connect=cfg.connect, link=cfg.link,
                       broker=str(self.broker), signed=self.auth is not None)  # fmt: skip
            topics = Topics(self.mission.name)
            interrupted = False  # Ctrl-C / SIGTERM: the end event says so, not "no outcome"
            bus = SwarmBus(self.broker, topics, self.id, self.sources, auth=self.auth,
                           future_limit=self._future_limit, on_stamp=self._on_stamp,
                           vehicles=self.ids, transport=self._bus_transport,
                           # and every vehicle near enough to avoid, whatever the graph
                           near_m=listen_radius_m(self.params))  # fmt: skip
            try:
                async with (
                    bus,
                    tlog.arecording(folder / TLOG if folder else None, tlog.gcs_address(cfg.gcs)),
                    self._open_link(cfg, self.id) as link,
                    self.journal.restoring(link),  # every changed parameter, at any exit
                    # exits first: restoring parameters must not be waited on by a lockstep
                    # emulator that still counts this vehicle as a member
                    _lockstep_member(link, cfg.lockstep),
                ):
                    self.bus, self.link = bus, link
                    vlog.event(None, "connected", peer=link.peer, flavour=link.flavour.name)
                    await self._adopt_limits(link)
                    await self._upload_fence(link)
                    try:
                        async with asyncio.TaskGroup() as tg:
                            await self._loop(tg)
                        if self._interrupt is not None:
                            # stopped under the law, and the autopilot holds (or lands)
                            interrupted = True
                            self.machine.outcome, self.machine.success = None, False
                            self._final_status(bus, "interrupted")
                            await self._drain_status()
                            return 130
                    except asyncio.CancelledError:
                        task = asyncio.current_task()
                        if task is not None:
                            task.uncancel()
                        interrupted = True
                        await self._safe_stop("interrupted")
                        self._final_status(bus, "interrupted")
                        await self._drain_status()
                        return 130
                    except BaseExceptionGroup as eg:
                        exc = eg.exceptions[0]
                        # a dead link or bus is named as such (LinkLost, BusFailed), and the
                        # vehicle left in the autopilot's hold / landing where it can be; the
                        # others are told it exited (a silent autopilot, WaitTimeout, too:
                        # else its retained status stays online and its followers fly on
                        # without it until their go timeout)
                        await self._safe_stop(f"error: {exc}")
                        self._final_status(bus, f"error: {exc}")
                        await self._drain_status()
                        raise exc from None
                    if not self.machine.success and self.machine.outcome:
                        log.error("%s: %s", self.id, self.machine.outcome)
                    self._final_status(bus, self.machine.outcome or "")
                    await self._drain_status()
            except (WaitTimeout, PeerError, CommandRejected, ResourceFailed) as exc:
                vlog.event(None, "error", error=str(exc))
                log.error("%s: %s", self.id, exc)
                return 1
            finally:
                outcome = self.machine.outcome or ("interrupted" if interrupted else None)
                vlog.event(None, "end", outcome=outcome, counters=self.counters())
        return 0 if self.machine.success else 1

    def counters(self) -> dict[str, object]:
        def percentile_ms(q: float) -> float:
            total = int(self.latency_hist.sum())
            if total == 0:
                return 0.0
            k = int(np.searchsorted(np.cumsum(self.latency_hist), q / 100.0 * total))
            return (k + 0.5) * LATENCY_BIN_MS

        out: dict[str, object] = {
            "ticks": self.ticks,
            "overruns": self.overruns,
            "lockstep_late": self.lockstep_late,
            "nonfinite_telemetry": self.nonfinite_telemetry,
            "nonfinite_setpoints": self.nonfinite_setpoints,
            "resyncs": self.controller.resyncs,
            "drag_per_s": round(self.drag.per_s, 3),
            "velocity_restarts": self.velocity.restarts,
            "command_delay_s": self.link.command_delay_s() if hasattr(self, "link") else None,
            "latency_ms_median": percentile_ms(50.0),
            "latency_ms_p99": percentile_ms(99.0),
            "cpu_s": time.process_time(),
            "wall_s": self._wall() - self._t_wall0,
        }
        if hasattr(self, "link"):
            out["mavlink"] = self.link.counters()
        if hasattr(self, "bus"):
            out["bus"] = dict(self.bus.counters)
        # each neighbour's clock minus ours, as taken out of its stamps (fly/clocks.py)
        out["clocks_s"] = {
            vid: round(-self.clocks.correction(vid), 4) for vid in sorted(self.clocks.offsets())
        }
        return out

    def _final_status(self, bus: SwarmBus, detail: str) -> None:
        bus.set_status(
            StatusMsg(
                self.id,
                False,
                self.machine.phase.value,
                None,
                f"exited: {detail}",
                digest=self.digest,
            )  # fmt: skip
        )

    async def _drain_status(self) -> None:
        """Give the bus a moment to send the final retained status (bounded)."""
        await self.bus.flush_status(0.5)

    def interrupt(self) -> bool:
        """The first Ctrl-C or SIGTERM. A vehicle flying the formation law stops under it, as
        on a swarm hold (every repulsion on, the followers on their slots), its autopilot then
        holds (or lands: ``stop_action``), and the companion exits 130. Handing a formation at
        speed straight to each autopilot's own hold let one vehicle brake into another's path
        (docs/companion.md, Stop first). False when there is nothing to stop under the law, or
        on the second signal: the caller cancels, and the autopilot takes over at once."""
        m = self.machine
        if self._interrupt is not None or not hasattr(self, "link"):
            return False
        if m.stopping is None and m.phase not in LAW_PHASES:
            return False
        self._interrupt = "requested"
        log.warning(
            "%s: interrupted: stopping under the formation law, then %s (again: at once)",
            self.id, m.stopping or self.cfg.stop_action,
        )  # fmt: skip
        return True

    async def _safe_stop(self, why: str) -> None:
        """Leave the vehicle in the autopilot's own hold (or land) when we stop mid-flight."""
        st = self.link.status() if hasattr(self, "link") else None
        ended = (Phase.DONE, Phase.HOLD, Phase.LAND, Phase.PAUSED, Phase.RTL)
        stopping = self.machine.stopping  # a hold or land not yet handed over: hand it now
        if st is None or not st.armed or (self.machine.phase in ended and stopping is None):
            return
        action = self.cfg.stop_action if stopping is None else stopping
        self.vlog.event(None, "safe_stop", why=why, action=action)
        try:
            async with asyncio.timeout(5.0):
                await (self.link.land() if action == "land" else self.link.hold())
        except (TimeoutError, WaitTimeout, CommandRejected, ResourceFailed) as exc:
            log.error("%s: could not %s on stop: %s", self.id, action, exc)

    # -- the loop --------------------------------------------------------------------------

    async def _loop(self, tg: asyncio.TaskGroup) -> None:
        m = self.machine
        while not m.finished:
            self.bus.check()  # a failed bus loop ends the flight here, named (BusFailed)
            kin = await self.link.next_kinematics(timeout_s=5.0)
            if not finite_kinematics(kin):
                # one NaN sample must not become a NaN setpoint: drop it, count it, fly on
                self.nonfinite_telemetry += 1
                if self.nonfinite_telemetry == 1 or self.nonfinite_telemetry % 100 == 0:
                    log.warning(
                        "%s: dropped a non-finite LOCAL_POSITION_NED (%d so far)",
                        self.id, self.nonfinite_telemetry,
                    )  # fmt: skip
                if self.cfg.lockstep:
                    self.link.answer_step(kin.time_boot_s)
                continue
            self.drag.update(kin, self.link.attitude())
            kin = self._consistent(kin)
            if (
                self._next_tick is not None
                and kin.time_boot_s < self._next_tick - self._tick_slack_s
                and self._action_done is None
                and self._action_failed is None
            ):
                # between control ticks: nothing to decide (telemetry is ~2x the rate)
                if self.cfg.lockstep:
                    self.link.answer_step(kin.time_boot_s)
                continue
            obs, q, v = self._observe(kin)
            prev, seen, stopping = m.phase, len(m.history), m.stopping
            action = m.update(obs)
            for _, phase, why in m.history[seen:]:  # one update may pass several (the gate)
                self._on_phase(prev, phase, obs.t_s, q, why)
                prev = phase
            if stopping is not None and m.stopping is None and action is not None:
                # stopped under the law (or stop_s ran out): the autopilot takes over
                self.vlog.event(obs.t_s, "stopped", then=action, stopped=obs.stopped,
                                speed_m_s=round(float(np.linalg.norm(v)), 3))  # fmt: skip
            if action is not None:
                self._start_action(tg, action)
            if self.cfg.lockstep and obs.connected:
                await self._share_step(self._swarm_t(kin.time_boot_s), q, v)
            self._maybe_control(kin, obs, q, v)
            if self._streaming_since is None and obs.connected and not self.cfg.lockstep:
                self._publish_state(self._swarm_t(kin.time_boot_s), q, v, None, rate_hz=2.0)
            self._publish_status(self._swarm_t(kin.time_boot_s))
            if self.cfg.lockstep:
                self.link.answer_step(kin.time_boot_s)  # after the setpoint: the step is done
            if self._interrupt == "applied" and m.stopping is None and m.pending is None:
                return  # interrupted: stopped, and the autopilot's hold (or landing) is in

    async def _share_step(self, now: float, q: np.ndarray, v: np.ndarray) -> None:
        """Lockstep: publish this step's state (with the reference the controller will start
        the step from) and wait, bounded, for the state of this step of every neighbour that
        was in step with us at the last one; so the step is computed on neighbours exactly as
        fresh as its own measurement (DESIGN: time, docs/emulator.md)."""
        ref = self._ref_next if self._mode() is not None else None
        period = 1.0 / self.cfg.rate_hz
        self._publish_state(now, q, v, None, rate_hz=math.inf, reference=ref)
        bus = self.bus

        def their_t(vid: str) -> float | None:
            st = bus.neighbours.get(vid)
            return None if st is None else st.t_s - self.clocks.correction(vid)

        waited = []
        for vid in self.sources:
            t_j = their_t(vid) if vid != self.id else None
            if t_j is not None and t_j >= now - 1.5 * period and t_j < now - 0.5 * period:
                waited.append(vid)  # in step at the last tick, not yet at this one
        if not waited:
            return

        def all_in() -> bool:
            return all((their_t(vid) or -math.inf) >= now - 0.5 * period for vid in waited)

        t0 = self._wall()
        if await bus.wait_states(all_in, self._barrier_bound_s()):
            self._barrier_waits.append(self._wall() - t0)
        else:
            self.lockstep_late += 1

    def _barrier_bound_s(self) -> float:
        """How long the step barrier waits: three times the 90th percentile of the last 200
        complete barriers (at least BARRIER_MIN_S, at most ``lockstep_wait_s``). A neighbour
        whose question was lost (emulated loss) skips the step and never publishes it; at 20 %
        loss some neighbour of five missed most steps, and a fixed 1 wall s wait for it
        slowed a run to 0.07x real time. A busy machine's slower broker raises the bound."""
        waits = self._barrier_waits
        if len(waits) < 20:
            return self.cfg.lockstep_wait_s
        p90 = float(np.percentile(np.fromiter(waits, float, len(waits)), 90.0))
        return min(self.cfg.lockstep_wait_s, max(BARRIER_MIN_S, 3.0 * p90))

    def _consistent(self, kin: Kinematics) -> Kinematics:
        """The sample with its velocity made consistent with its position (fly/velocity.py:
        PX4's EKF2 reports velocities 0.3-0.6 m/s off its positions after braking)."""
        v = self.velocity.correct(
            kin.time_boot_s, np.array(kin.pos_ned_m), np.array(kin.vel_ned_m_s)
        )
        return dataclasses.replace(kin, vel_ned_m_s=(float(v[0]), float(v[1]), float(v[2])))

    def _swarm_t(self, t_boot: float) -> float:
        off = self.link.unix_minus_boot_s()
        return t_boot + (off if off is not None else 0.0)

    def _observe(self, kin: Kinematics) -> tuple[Observation, np.ndarray, np.ndarray]:
        link, bus, m = self.link, self.bus, self.machine
        t = kin.time_boot_s
        if self._frame is None and link.origin() is not None:
            origin = link.origin()
            assert origin is not None
            self._frame = VehicleFrame.between(origin, self._origin)
            self.vlog.event(t, "frame", origin=origin, offset_m=self._frame.offset_m)
        st = link.status()
        if self._frame is None or st is None:
            return Observation(t_s=t), np.zeros(3), np.zeros(3)
        q = self._frame.position_to_mission(kin.pos_ned_m)
        v = self._frame.vector_to_mission(kin.vel_ned_m_s)
        if not st.armed:
            # where it stands on its own estimate, which the take-off climbs from (PX4: the
            # position estimate plus the height; ArduCopter: home, set at arming from it);
            # home before arming may be another estimate (a drifting EKF moved it since)
            self._ground_z = float(q[2])
        ground_z = self._ground_z
        if ground_z is None:
            home = link.home() if hasattr(link, "home") else None
            ground_z = geodetic_to_mission(home, self._origin)[2] if home is not None else 0.0
        self._alt_rel = float(self.start_m[2] - ground_z)
        now = self._swarm_t(t)
        self._observe_clocks(t, now)
        for severity, text in link.take_statustexts():
            self.vlog.event(t, "statustext", severity=severity, text=text)
        commands = [c for c in bus.take_commands() if c.vehicle in (None, self.id)]
        view = self.view
        for kind, fields in view.observe_statuses(bus, t, now, self._wall()):
            self.vlog.event(t, kind, **fields)
        statuses = bus.statuses
        swarm_ready = view.swarm_ready(statuses, now)
        leader_phase, leader_success = view.leader(bus, now)
        followers_ready, followers_in_slot = view.followers(statuses, bus.neighbours, now)
        p = self.params
        going = m.phase is Phase.GO
        world = None
        if going or m.phase is Phase.ARRIVED:
            world, _ = self._world(now, q, v, reference=False)  # measured states (the report's)
        view.judge_slot(p, q, v, now, bus.neighbours, world)
        arrived = view.arrived(t, going, followers_in_slot)
        stalled = False
        if self.is_leader and going:
            esc = self.controller.escape
            i = self.index
            escape_left = p.escape.enabled and (
                int(esc.activations[i]) < p.escape.max_activations or bool(esc.active[i])
            )
            stalled = view.stalled(p, t, q, escape_left)
        cmd = commands[-1].command if commands else None
        to_all = not commands or commands[-1].vehicle is None
        if self._interrupt == "requested":
            # the interrupt, as a swarm command to this vehicle: it stops under the law first
            self._interrupt = "applied"
            cmd, to_all = self.cfg.stop_action, True
            self.vlog.event(t, "safe_stop", why="interrupted", under_law=True,
                            action=m.stopping or cmd)  # fmt: skip
        # stopped: within the arrival speed for STOPPED_S (a hold or land then hands over)
        slow = float(np.linalg.norm(v)) <= self.tol.goal_speed_m_s
        if not slow:
            self._slow_since = None
        elif self._slow_since is None:
            self._slow_since = t
        if commands:
            self.vlog.event(t, "command", command=cmd, sender=commands[-1].sender)
        gate_open, gate_waiting, start_refused = (
            self._gate(now) if m.phase in STARTUP_PHASES else (False, "", None)
        )
        obs = Observation(
            t_s=t,
            connected=True,
            healthy=st.gps_ok and st.home_set and st.prearm_ok,
            armed=st.armed,
            # the take-off's own tolerance (real autopilots level off 0.1-0.3 m short), not
            # the assembly's
            at_altitude=st.armed and q[2] >= self.start_m[2] - self.tol.takeoff_m,
            offboard_mode=st.mode == link.flavour.offboard.name,
            streaming_since_s=self._streaming_since,
            swarm_ready=swarm_ready,
            in_slot=view.in_slot,
            followers_ready=followers_ready,
            leader_phase=leader_phase,
            leader_lost=view.leader_lost,
            leader_success=leader_success,
            arrived=arrived,
            preflight_error=view.preflight(q, now, st.armed, bus.neighbours, st.h_acc_m)
            if m.phase in (Phase.CONNECT, Phase.HEALTHY, Phase.GATE)
            else None,
            gate_open=gate_open,
            gate_waiting=gate_waiting,
            start_refused=start_refused,
            stalled=stalled,
            landed=st.landed_state == 1 or not st.armed,
            stopped=self._slow_since is not None and t - self._slow_since >= STOPPED_S,
            command=cmd,
            command_to_all=to_all,
            action_done=self._action_done,
            action_failed=self._action_failed,
        )
        self._action_done = None
        self._action_failed = None
        return obs, q, v

    def _gate(self, now: float) -> tuple[bool, str, str | None]:
        """The arming gate on this vehicle's view of the bus (SwarmView.gate)."""
        return self.view.gate(self.bus, now, str(self.broker))

    @property
    def _seen_online(self) -> set[str]:
        return self.view.seen_online

    def _future_limit(self, vid: str) -> float | None:
        """The latest time a state of ``vid`` may carry now: our clock at the last tick (behind
        by one tick at most) plus its measured lead, plus slack (ClockOffsets.future_limit).
        None before our clock is on UNIX time (there is nothing to compare with)."""
        if self._swarm_now is None:
            return None
        return self.clocks.future_limit(vid, self._swarm_now, self.cfg.future_slack_s)

    def _on_stamp(self, vid: str, t_msg_s: float) -> None:
        """Every authentic state's stamp, as it arrives: an offset sample once our own clock is
        on UNIX time (our clock at the last tick: at most a tick behind)."""
        if self._swarm_now is None:
            return
        if self.clocks.observe_offset(vid, t_msg_s, self._swarm_now):
            self._clock_noted(vid)

    def _clock_noted(self, vid: str) -> None:
        """Say that a neighbour's clock offset is now taken out of its stamps, or no longer."""
        off = self.clocks.correction(vid)
        if abs(off) > 0.5 * self.clocks.resolvable_s:
            log.warning(
                "%s: %s's clock is %+.2f s off ours; its states are moved onto our clock",
                self.id, vid, -off,
            )  # fmt: skip
        self.vlog.event(None, "clock_offset", vehicle=vid, offset_s=-off)

    def _observe_clocks(self, t: float, now: float) -> None:
        # the receipts (liveness) once per tick; the offsets come with each state (_on_stamp),
        # once our own swarm clock is on UNIX time
        unix = self.link.unix_minus_boot_s() is not None
        self._swarm_now = now if unix else None
        for vid, st in self.bus.neighbours.items():
            self.clocks.observe(vid, st.seq, st.t_s, now, offset=False)
        # how old our own "now" (the newest telemetry) is: half of what a command on it takes
        # to reach the vehicle (TIMESYNC: telemetry age + downlink + uplink), links alike
        delay = self.link.command_delay_s()
        self.clocks.own_delay_s = 0.0 if delay is None else 0.5 * delay
        for vid, su in self.bus.statuses.items():
            # what a neighbour measures of us, from each new status (fly/clocks.py: two-way)
            if vid == self.id or self._clock_statuses.get(vid) is su or not su.clocks:
                continue
            self._clock_statuses[vid] = su
            mine = next((off for who, off in su.clocks if who == self.id), None)
            if mine is not None and self.clocks.observe_reverse(vid, mine, su.delay_s):
                self._clock_noted(vid)

    def _on_phase(self, prev: Phase, new: Phase, t: float, q: np.ndarray, why: str) -> None:
        log.info("%s: phase %s -> %s %s", self.id, prev.value, new.value, why)
        self.vlog.event(
            t, "phase", phase=new.value, previous=prev.value, why=why, swarm_t_s=self._swarm_t(t),
            q_m=[round(float(x), 3) for x in q],
            # what the flight so far cost (benchmarks/bench_companion.py: CPU per tick in flight)
            cpu_s=round(time.process_time(), 4), wall_s=round(time.perf_counter() - self._t_wall0, 4),
            ticks=self.ticks,
        )  # fmt: skip
        if new in (Phase.ASSEMBLE, Phase.GO):
            self.controller.reset_reference()
        if new in (Phase.ARRIVED, Phase.HOLD, Phase.LAND, Phase.PAUSED, Phase.RTL):
            self.controller.hold_point = None  # hold here until the autopilot mode is in
            self.controller.begin_stop()
            self._slow_since = None
        if new is Phase.OFFBOARD:
            # hold at the mission start point (straight above the takeoff spot), or where a
            # resumed vehicle is paused
            resumed = prev is Phase.PAUSED
            self.controller.hold_point = q.copy() if resumed else self.start_m.copy()
        if new is Phase.GO:
            self.controller.escape = self.controller.escape.__class__.initial(self.params.n, t)
            self.view.start_go(t)

    def _start_action(self, tg: asyncio.TaskGroup, action: Action) -> None:
        """One vehicle action at a time: a new one (a land on a failed start-up, a hold on a
        swarm command) supersedes the one still running (its retries are cancelled first)."""
        before = self._action_task
        if before is not None and not before.done():
            self.vlog.event(None, "action_superseded", action=action)
            before.cancel()
        else:
            before = None
        self._action_task = tg.create_task(self._run_action(action, after=before))

    async def _run_action(self, action: Action, after: asyncio.Task[None] | None = None) -> None:
        if after is not None:
            await asyncio.wait([after])  # the superseded action's command is off the link first
        link = self.link
        t0 = self._wall()
        try:
            if action == "arm_takeoff":
                await self._arm_takeoff()
            elif action == "enter_offboard":
                await link.enter_offboard()
            elif action == "hold":
                await link.hold()
            elif action == "rtl":
                await link.rtl()
            else:
                await link.land()
        except (CommandRejected, WaitTimeout) as exc:
            log.error("%s: %s failed: %s", self.id, action, exc)
            self.vlog.event(None, "action_failed", action=action, error=str(exc))
            self._action_failed = (action, str(exc))
            return
        self.vlog.event(None, "action_done", action=action, wall_s=self._wall() - t0)
        self._action_done = action

    async def _arm_takeoff(self) -> None:
        """Arm and take off; an arming refusal that says "try again" is tried again for
        ``arm_retry_s`` of vehicle time (PX4 answers TEMPORARILY_REJECTED, "Resolve system
        health failures first", for a few seconds after its pre-arm checks first pass)."""
        link = self.link
        kin = link.kinematics()
        t0 = kin.time_boot_s if kin is not None else 0.0
        if link.flavour.name == "px4":  # its takeoff writes MIS_TAKEOFF_ALT: restored at the end
            await self.journal.remember(link, "MIS_TAKEOFF_ALT")
        while True:
            try:
                await link.takeoff(self._alt_rel)
                return
            except CommandRejected as exc:
                st, kin = link.status(), link.kinematics()
                now = kin.time_boot_s if kin is not None else t0
                if (
                    exc.result_name.rsplit(".", 1)[-1] not in _TRY_AGAIN
                    or (st is not None and st.armed)
                    or now - t0 >= self.cfg.arm_retry_s
                ):
                    raise
                self.vlog.event(now, "arm_retry", error=str(exc))
                await asyncio.sleep(1.0)

    # -- control ---------------------------------------------------------------------------

    def _mode(self) -> Mode | None:
        ph = self.machine.phase
        if self.machine.stopping is not None:
            return "stop"  # a hold or land: stop under the law before the autopilot takes over
        if ph in (Phase.OFFBOARD, Phase.WAIT_SWARM):
            return "hold_point"
        if ph in (Phase.ASSEMBLE, Phase.READY):
            return "assemble"
        if ph is Phase.GO:
            return "go"
        st = self.link.status()
        if ph is Phase.ARRIVED and st is not None and st.mode == self.link.flavour.offboard.name:
            # linger as a formation (the followers on their slots on the leader, every
            # repulsion on), not each vehicle on a point of its own
            return "stop"
        if (
            ph in (Phase.HOLD, Phase.LAND, Phase.PAUSED, Phase.RTL)
            and st is not None
            and st.mode == self.link.flavour.offboard.name
            and self.machine.pending is not None
        ):
            return "hold_point"  # keep the stream alive until the hold/land mode is in
        return None

    def _maybe_control(
        self, kin: Kinematics, obs: Observation, q: np.ndarray, v: np.ndarray
    ) -> None:
        mode = self._mode()
        if mode is None or self._frame is None:
            self._streaming_since = None
            self._next_tick = None
            self._tick_t = self._ref_next = None
            return
        t = kin.time_boot_s
        period = 1.0 / self.cfg.rate_hz
        if self._next_tick is not None and t < self._next_tick - self._tick_slack_s:
            return
        if self._next_tick is None:
            self._next_tick = t + period
        elif t > self._next_tick + period:
            self.overruns += 1
            self._next_tick = t + period
        else:
            self._next_tick += period
        now = self._swarm_t(t)
        # how long after this measurement the setpoint acts (TIMESYNC; 0 when unknown)
        ahead = min(max(self.link.command_delay_s() or 0.0, 0.0), MAX_AHEAD_S)
        if abs(ahead - self._ahead_logged) > 0.02:
            self._ahead_logged = ahead
            self.vlog.event(now, "command_delay", s=round(ahead, 3))
        world, leader_axis = self._world(now, q, v, ahead_s=ahead)
        sp = self.controller.step(world, mode, leader_axis, self._silent_balls(now), ahead_s=ahead)
        if not (np.isfinite(sp.vel_m_s).all() and np.isfinite(sp.acc_m_s2).all()):
            # never on the wire: the autopilot keeps the last good setpoint (and fails safe
            # after its own timeout if this goes on); the reference starts over from the
            # measurement at the next tick
            self.nonfinite_setpoints += 1
            self.vlog.event(now, "nonfinite_setpoint", count=self.nonfinite_setpoints)
            self.controller.reset_reference()
            return
        # in the autopilot's own velocity estimate, which reads v + bias (fly/velocity.py): what
        # it holds at v_sp + bias moves the vehicle at v_sp, so an EKF2 bias cannot push a
        # follower off its slot
        bias = self.velocity.bias_m_s
        if float(np.max(np.abs(bias - self._bias_logged))) > 0.2:
            self._bias_logged = bias.copy()
            self.vlog.event(now, "velocity_bias", ned_m_s=[round(float(x), 2) for x in bias])
        vel_ned = self._frame.vector_to_ned(sp.vel_m_s) + bias
        g = self._ff_gain_xy
        acc = sp.acc_m_s2 * np.array([g, g, 1.0])
        c = self.drag.per_s
        if abs(c - self._drag_logged) > 0.05:
            self._drag_logged = c
            self.vlog.event(now, "drag", per_s=round(c, 3), evidence=round(self.drag.evidence, 1))
        if self._drag_ff:
            # what holds the setpoint's horizontal speed against the measured drag
            acc = acc + c * np.array([sp.vel_m_s[0], sp.vel_m_s[1], 0.0])
        acc_ned = self._frame.vector_to_ned(acc)
        self.link.send_setpoint(
            (float(vel_ned[0]), float(vel_ned[1]), float(vel_ned[2])),
            (float(acc_ned[0]), float(acc_ned[1]), float(acc_ned[2])),
        )
        latency_ms = (self._wall() - kin.rx_perf_s) * 1000.0
        self.latency_hist[min(int(latency_ms / LATENCY_BIN_MS), LATENCY_BINS)] += 1
        self.ticks += 1
        self.last_setpoint_enu = (sp.vel_m_s, sp.acc_m_s2)
        if self._streaming_since is None:
            self._streaming_since = t
        phase = self.machine.phase.value
        self.vlog.sample(now, phase, q, v, sp, latency_ms, int(world.present.sum()))
        if self.cfg.lockstep:
            # the controller's reference at the next tick (its semi-implicit Euler step)
            dt = 0.0 if self._tick_t is None else min(max(0.0, now - self._tick_t), 0.2)
            v_next = sp.v_ref_m_s + sp.acc_m_s2 * dt
            self._ref_next = (sp.q_ref_m + v_next * dt, v_next, sp.acc_m_s2)
            self.last_sp = sp
            self._tick_t = now
        else:
            self._publish_state(now, q, v, sp, rate_hz=self.cfg.state_hz)

    def _publish_state(
        self,
        now: float,
        q: np.ndarray,
        v: np.ndarray,
        sp: Setpoint | None,
        *,
        rate_hz: float,
        reference: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> None:
        """This vehicle's state on the bus at ``rate_hz`` (also before take-off, so the others
        can check their separation on the ground)."""
        if now - self._last_pub < 1.0 / rate_hz - 1e-6:
            return
        self._last_pub = now
        self._seq += 1
        ax = None if sp is None else sp.escape_axis
        esc_active = False if sp is None else sp.escape_active
        q_ref = v_ref = acc = None
        ref_ahead = 0.0
        if sp is not None:
            q_ref, v_ref, acc = sp.q_ref_m, sp.v_ref_m_s, sp.acc_m_s2
            ref_ahead = sp.ref_ahead_s
        elif reference is not None and self.last_sp is not None:
            q_ref, v_ref, acc = reference  # the escape field's latch holds between ticks
            esc_active, ax = self.last_sp.escape_active, self.last_sp.escape_axis
            ref_ahead = self.last_sp.ref_ahead_s

        def vec(x: np.ndarray) -> tuple[float, float, float]:
            return (float(x[0]), float(x[1]), float(x[2]))

        self.bus.publish_state(
            StateMsg(
                vehicle_id=self.id,
                seq=self._seq,
                t_s=now,
                q_m=vec(q),
                v_m_s=vec(v),
                phase=self.machine.phase.value,
                healthy=True,
                escape_active=esc_active,
                escape_axis=None if ax is None else vec(ax),
                a_m_s2=None if acc is None else vec(acc),
                q_ref_m=None if q_ref is None else vec(q_ref),
                v_ref_m_s=None if v_ref is None else vec(v_ref),
                ref_ahead_s=ref_ahead,
                in_slot=self.view.in_slot,
            )
        )

    def _silent_balls(self, now: float) -> Balls | None:
        """Neighbours that flew and went silent, as obstacles (SwarmView.silent_balls; the
        same autopilot as ours assumed)."""
        return self.view.silent_balls(self.bus, now, self.params, self.link.flavour.name)

    def _publish_status(self, now: float) -> None:
        m = self.machine
        if now - self._status_t >= 1.0:
            self._status_t = now
            offsets = sorted(self.clocks.offsets().items())[:MAX_CLOCKS]
            self._clock_report = tuple((vid, round(off, 4)) for vid, off in offsets)
        self.bus.set_status(
            StatusMsg(
                self.id,
                True,
                m.phase.value,
                self._status_t,
                detail=m.outcome or "",
                in_slot=self.view.in_slot,
                obstructed=self.view.obstructed,
                digest=self.digest,
                # passed its own pre-arm checks (past the healthy phase, not failed)
                healthy=m.phase not in (Phase.CONNECT, Phase.HEALTHY, Phase.FAILED),
                clocks=self._clock_report,
                delay_s=min(self.clocks.own_delay_s, MAX_DELAY_S),
            )
        )

    def _world(
        self,
        now: float,
        q: np.ndarray,
        v: np.ndarray,
        *,
        reference: bool = True,
        ahead_s: float = 0.0,
    ) -> tuple[World, tuple[np.ndarray, bool] | None]:
        """The swarm at ``now``: this vehicle at ``q, v`` and the neighbours fresh at ``now``
        at their reference states (``reference``, what the formation law runs on) or measured
        ones, extrapolated to ``now + ahead_s`` (when this tick's setpoint acts)."""
        n = self.params.n
        qs = np.zeros((n, 3))
        vs = np.zeros((n, 3))
        present = np.zeros(n, dtype=bool)
        qs[self.index], vs[self.index], present[self.index] = q, v, True
        leader_axis = None
        lead_id = self.ids[self.leader]
        fresh = self.bus.fresh_neighbours(
            lambda vid, st: self.view.age(vid, now), self.cfg.neighbour_max_age_s
        )
        for vid, st in fresh.items():
            j = self.ids.index(vid)
            qs[j], vs[j] = extrapolate(
                st,
                now + ahead_s - self.clocks.correction(vid),
                0.5 + ahead_s,
                reference=reference,
            )
            present[j] = True
            if vid == lead_id:
                ax = st.escape_axis
                leader_axis = (np.zeros(3) if ax is None else np.asarray(ax), st.escape_active)
        return World(now, qs, vs, present), leader_axis
