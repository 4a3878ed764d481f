"""asyncio server: one UDP endpoint per vehicle, the physics tick and the telemetry tick.

The loop body reads "advance the clock -> step physics and autopilots -> deliver due datagrams ->
send due telemetry". Received datagrams are decoded with one pymavlink parser per (vehicle,
peer) and handed to ``protocol`` at once; its replies go out immediately.

In lockstep (``Config.lockstep``) the clock is a ceiling and the steps stop at the members'
open questions (``sim_bridge.lockstep``): the loop waits, bounded by ``lockstep_wait_s`` of wall
time, until each member has answered the position it was sent, then steps on.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import heapq
import json
import logging
import math
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from struct import error as struct_error
from types import TracebackType
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav

from . import telemetry as tm
from .clock import SimClock
from .config import Config
from .faults import Faults
from .firmware import (
    ARDU_ESTIMATOR,
    PX4_ESTIMATOR,
    ArduPosControl,
    Estimator,
    PositionController,
    Px4PosControl,
)
from .geo import Layout, layout, ned_to_geodetic
from .lockstep import LEAVE_TS1, Lockstep
from .params import ParamStore
from .physics import F64, Physics
from .protocol import PERSONALITIES, VehicleLink
from .signing import VehicleSigning
from .telemetry import Schedule, Snapshot
from .vehicle import Flavour, Timing, Vehicle

log = logging.getLogger(__name__)

Addr = tuple[str, int]
LOOPBACK = "127.0.0.1"
#: A peer that has not sent anything for this long (wall seconds) is no longer sent to.
PEER_TIMEOUT_S = 10.0
#: Shortest wall-clock sleep between ticks (batches work at high speed-ups).
MIN_SLEEP_S = 0.002
#: At most this much simulated time is stepped in one tick; beyond it the clock slips.
MAX_CATCH_UP_S = 0.25
#: Receive buffer asked for each vehicle socket (absorbs bursts of datagrams).
RCVBUF_BYTES = 1 << 20
#: ``--speedup max`` while no controller is a lockstep member (boot, before the companions
#: connect): nobody's answers pace the clock, so it runs at this fixed rate.
FREE_RUN_SPEEDUP = 20.0
#: TIMESYNC's message id: inbound datagrams are peeked for lockstep answers by it.
_TIMESYNC = mav.MAVLINK_MSG_ID_TIMESYNC
_LOCAL_POSITION_COLUMN = tm.STREAM_COLUMN[mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED]
#: --truth-out's rate of simulated time [Hz]
TRUTH_HZ = 10.0


@dataclass
class LinkStats:
    rx_datagrams: int = 0
    rx_bytes: int = 0
    tx_datagrams: int = 0
    tx_errors: int = 0
    parse_errors: int = 0
    peers_seen: int = 0


@dataclass(order=True)
class _Delayed:
    due_s: float
    seq: int
    inbound: bool = field(compare=False)
    index: int = field(compare=False)
    data: bytes = field(compare=False)
    addr: Addr = field(compare=False)


class _Writer:
    """File-like sink of one vehicle's pymavlink encoder: ``write`` sends to all its peers."""

    def __init__(self, emu: Emulator, index: int) -> None:
        self.emu = emu
        self.index = index

    def write(self, buf: bytes) -> None:
        self.emu.send_raw(self.index, buf)


class _Endpoint(asyncio.DatagramProtocol):
    def __init__(self, emu: Emulator, index: int) -> None:
        self.emu = emu
        self.index = index

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.emu.on_datagram(self.index, data, (str(addr[0]), int(addr[1])))

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable from a peer that is gone: count it, keep serving.
        self.emu.stats[self.index].tx_errors += 1


class Emulator:
    """N emulated vehicles; use as ``async with Emulator(cfg) as emu: await emu.wait_closed()``."""

    def __init__(self, cfg: Config, *, wall: Any = time.monotonic) -> None:
        self.cfg = cfg
        n = cfg.n
        rng = np.random.default_rng(cfg.seed)
        self.layout: Layout = layout(cfg.world, cfg.starts_enu_m, rng, cfg.origin_offset_m)
        self.faults = Faults(cfg.faults, n, rng)
        self.phys = Physics(n)
        self.phys.tau_s[:] = cfg.lag_s
        self.phys.k_pos[:] = min(1.0, 1.0 / (4.0 * cfg.lag_s))
        if cfg.faults.any_wind:
            self.phys.drag_per_s = 0.3
            self.phys.k_int = 1.0 / cfg.lag_s
        personality = PERSONALITIES[cfg.autopilot]()
        self.personality = personality
        self.schedule = Schedule(n, personality.default_rates_hz, aligned=cfg.lockstep)
        timing = Timing(
            boot_s=cfg.boot_s, origin_s=cfg.ekf_origin_s, offboard_warmup_s=cfg.offboard_warmup_s
        )
        fw = cfg.firmware
        self.estimator: Estimator | None = None
        self.controller: PositionController | None = None
        if fw:
            spec = PX4_ESTIMATOR if personality.flavour is Flavour.PX4 else ARDU_ESTIMATOR
            # Its own stream of draws, so the ideal fidelity's draws stay what they were.
            self.estimator = Estimator(spec, n, np.random.default_rng([cfg.seed, 7]))
            ctrl = Px4PosControl if personality.flavour is Flavour.PX4 else ArduPosControl
            self.controller = ctrl(self.phys)
            # The SITL airframes' drag (fitted to the recordings), with or without wind.
            self.phys.drag_per_s = max(self.phys.drag_per_s, ctrl.DRAG_PER_S)
            if not personality.streams_origin():
                for i in range(n):
                    self.schedule.set_rate(i, mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, 0.0, 0.0)
        self.links: list[VehicleLink] = []
        self._dropped_out = False  # emulated loss dropped part of the last send
        self.encoders: list[mav.MAVLink] = []
        own = cfg.vehicle_signing_keys
        self.signing = [
            VehicleSigning(cfg.autopilot, (own[i] if i < len(own) else None) or cfg.signing_key)
            for i in range(n)
        ]
        for i in range(n):
            self.phys.place(i, self.layout.start_ned[i])
            params = ParamStore(personality.params, personality.encoding)
            for sysid_param in ("MAV_SYS_ID", "SYSID_THISMAV"):
                if params.index_of(sysid_param) is not None:
                    params.values[sysid_param] = float(i + 1)
            veh = Vehicle(
                i, personality.flavour, params, self.phys, timing, firmware=fw,
                takeoff_short_m=cfg.takeoff_short_m,
            )  # fmt: skip
            if fw:
                veh.events.append("boot")
            offset = cfg.clock_offsets_s[i] if i < len(cfg.clock_offsets_s) else 0.0
            self.links.append(
                VehicleLink(
                    i,
                    personality,
                    veh,
                    self.layout,
                    self.schedule,
                    self.faults,
                    firmware=fw,
                    clock_offset_s=offset,
                )
            )
            enc = mav.MAVLink(_Writer(self, i), srcSystem=i + 1, srcComponent=1)
            self.signing[i].attach(enc)
            self.encoders.append(enc)
        self.clock = SimClock(cfg.speedup if math.isfinite(cfg.speedup) else FREE_RUN_SPEEDUP, wall)
        self.lockstep: Lockstep | None = None
        if cfg.lockstep:
            hold = cfg.faults.latency_s + cfg.faults.jitter_s
            if hold > 0.0:
                # a question's stamp is whole ms and it is delivered at the first physics step
                # at or after its due time: two steps more, or time stops one step short of it
                hold += 2.0 / cfg.physics_hz
            self.lockstep = Lockstep(n, hold_s=hold)
            self._peek = [mav.MAVLink(None) for _ in range(n)]
        self._answer = asyncio.Event()
        self._wall = wall
        self.stats = [LinkStats() for _ in range(n)]
        self._transports: list[asyncio.DatagramTransport | None] = [None] * n
        self._parsers: list[dict[Addr, mav.MAVLink]] = [{} for _ in range(n)]
        self._peers: list[dict[Addr, float]] = [{} for _ in range(n)]
        self._fixed: list[list[Addr]] = []
        for i in range(n):
            dests = [(LOOPBACK, cfg.base_port + i)]
            if cfg.gcs_port is not None:
                dests.append((LOOPBACK, cfg.gcs_port))
            self._fixed.append(dests)
        self._delayed: list[_Delayed] = []
        self._delayed_seq = 0
        # the latest due time per direction, vehicle and peer: jitter delays, never reorders
        self._last_due: dict[tuple[bool, int, Addr], float] = {}
        self._snap: Snapshot | None = None
        self._unix_epoch_s = time.time()
        if fw and personality.flavour is Flavour.ARDUCOPTER:
            # SITL's GPS clock starts at its launch time truncated to a whole second.
            self._unix_epoch_s = float(math.floor(self._unix_epoch_s))
        self._tcp_servers: list[asyncio.AbstractServer] = []
        self._tcp_writers: list[set[asyncio.StreamWriter]] = [set() for _ in range(n)]
        self._dt = 1.0 / cfg.physics_hz
        self._ctrl_every = max(1, round(cfg.physics_hz / cfg.control_hz))
        self._steps = 0
        # --truth-out: (t, lat, lon, alt) of every vehicle at TRUTH_HZ of simulated time
        self._truth: list[tuple[float, F64, F64, F64]] = []
        self._truth_every = max(1, round(cfg.control_hz / TRUTH_HZ))
        self._ctrl_steps = 0
        self._tg: asyncio.TaskGroup | None = None
        self._entered = False
        self._closed = asyncio.Event()
        self.ticks = 0
        self.messages_sent = 0
        self._run_wall0: float | None = None

    # ------------------------------------------------------------ lifetime
    async def __aenter__(self) -> Emulator:
        if self._entered:
            raise RuntimeError("Emulator is not re-entrant")
        self._entered = True
        loop = asyncio.get_running_loop()
        try:
            reserved = {self.cfg.base_port + k for k in range(self.cfg.n)}
            if self.cfg.gcs_port is not None:
                reserved.add(self.cfg.gcs_port)
            for i in range(self.cfg.n):
                while True:
                    transport, _ = await loop.create_datagram_endpoint(
                        functools.partial(_Endpoint, self, i), local_addr=(LOOPBACK, 0)
                    )
                    # The kernel's ephemeral port must not be one the clients listen on.
                    if transport.get_extra_info("sockname")[1] not in reserved:
                        break
                    transport.close()
                self._transports[i] = transport
                sock = transport.get_extra_info("socket")
                if sock is not None:  # room for bursts
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
        except OSError:
            self._close_transports()
            raise
        self._tg = asyncio.TaskGroup()
        await self._tg.__aenter__()
        if self.cfg.tcp_base_port is not None:
            try:
                for i in range(self.cfg.n):
                    server = await asyncio.start_server(
                        functools.partial(self._tcp_accept, i),
                        LOOPBACK,
                        self.cfg.tcp_base_port + 10 * i,
                    )
                    self._tcp_servers.append(server)
            except OSError:
                self._close_transports()
                await self._tg.__aexit__(None, None, None)
                raise
        self._tg.create_task(self._run(), name="sim_bridge tick")
        if self.cfg.stats_s > 0:
            self._tg.create_task(self._report_stats(), name="sim_bridge stats")
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._closed.set()
        assert self._tg is not None
        self._close_tcp()
        try:
            await self._tg.__aexit__(exc_type, exc, tb)
        finally:
            self._close_transports()
            self.log_summary()
            if self.cfg.stats_out is not None:
                self.cfg.stats_out.write_text(json.dumps(self.stats_dict(), indent=2) + "\n")
            if self.cfg.truth_out is not None:
                self.write_truth(self.cfg.truth_out)

    def close(self) -> None:
        """Ask the emulator to stop; ``wait_closed`` returns and the tasks end."""
        self._closed.set()

    async def wait_closed(self) -> None:
        await self._closed.wait()

    def _close_tcp(self) -> None:
        for server in self._tcp_servers:
            server.close()
        for writers in self._tcp_writers:
            for w in writers:
                w.close()

    def tcp_port(self, i: int) -> int | None:
        """TCP port vehicle ``i`` listens on (``--tcp``), or None."""
        base = self.cfg.tcp_base_port
        return None if base is None else base + 10 * i

    async def _tcp_accept(
        self, i: int, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        # The connection's lifetime belongs to the emulator's TaskGroup, not to the server.
        if self._closed.is_set() or self._tg is None:
            writer.close()
            return
        self._tg.create_task(self._tcp_serve(i, reader, writer), name=f"sim_bridge tcp {i}")

    async def _tcp_serve(
        self, i: int, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        """One TCP client of vehicle ``i`` (like SITL's SERIAL0): it gets every stream."""
        peer = writer.get_extra_info("peername")
        addr: Addr = ("tcp", int(peer[1]) if peer else 0)
        parser = mav.MAVLink(None, srcSystem=i + 1, srcComponent=1)
        parser.robust_parsing = True
        self._tcp_writers[i].add(writer)
        log.info("vehicle %d: TCP client %s", i, peer)
        try:
            while data := await reader.read(65536):
                self.stats[i].rx_datagrams += 1
                self.stats[i].rx_bytes += len(data)
                self._handle_bytes(i, data, parser, addr)
        except ConnectionError:
            pass
        finally:
            self._tcp_writers[i].discard(writer)
            writer.close()
            log.info("vehicle %d: TCP client %s gone", i, peer)

    def _close_transports(self) -> None:
        for t in self._transports:
            if t is not None:
                t.close()

    def local_port(self, i: int) -> int:
        t = self._transports[i]
        assert t is not None
        return int(t.get_extra_info("sockname")[1])

    @property
    def now_s(self) -> float:
        return self.phys.t_s

    # ----------------------------------------------------------- receiving
    def on_datagram(self, i: int, data: bytes, addr: Addr) -> None:
        st = self.stats[i]
        st.rx_datagrams += 1
        st.rx_bytes += len(data)
        if self.lockstep is not None:
            self._peek_answer(i, data)
        if self.faults.drop_in():
            return
        if self.faults.delays:
            self._delay(True, i, data, addr)
            return
        self._receive(i, data, addr)

    def _peek_answer(self, i: int, data: bytes) -> None:
        """A lockstep answer counts when it reaches the socket, before emulated loss and latency:
        lockstep is the simulation's clock, not part of the simulated link."""
        v2 = len(data) >= 10 and data[0] == 0xFD and data[7:10] == bytes((_TIMESYNC, 0, 0))
        v1 = len(data) >= 6 and data[0] == 0xFE and data[5] == _TIMESYNC
        if not (v1 or v2) or self.lockstep is None:
            return
        peek = self._peek[i]
        peek.buf, peek.buf_index = bytearray(), 0
        try:
            msgs = peek.parse_buffer(data) or []
        except (mav.MAVError, struct_error, ValueError, IndexError, TypeError):
            return
        now_ms = int(round(self.phys.t_s * 1000.0))
        for msg in msgs:
            if msg.get_type() != "TIMESYNC" or msg.tc1 != 0:
                continue
            if msg.ts1 == LEAVE_TS1:
                self.lockstep.left(i)
                self._answer.set()
                continue
            stamp_ms = int(msg.ts1) // 1_000_000
            if stamp_ms >= 0 and self.lockstep.answered(i, stamp_ms, now_ms):
                self._answer.set()

    def _receive(self, i: int, data: bytes, addr: Addr) -> None:
        peers = self._peers[i]
        if addr not in peers:
            self.stats[i].peers_seen += 1
            if addr not in self._fixed[i]:
                log.info("vehicle %d: new peer %s:%d", i, *addr)
        peers[addr] = self._wall()
        parser = self._parsers[i].get(addr)
        if parser is None:
            parser = mav.MAVLink(None, srcSystem=i + 1, srcComponent=1)
            parser.robust_parsing = True
            self.signing[i].attach(parser)
            self._parsers[i][addr] = parser
        self._handle_bytes(i, data, parser, addr)

    def _handle_bytes(self, i: int, data: bytes, parser: mav.MAVLink, addr: Addr) -> None:
        """Decode ``data`` with the peer's parser; act on each message and send the replies."""
        try:
            msgs = parser.parse_buffer(data) or []
        except (mav.MAVError, struct_error, ValueError, IndexError, TypeError) as exc:
            self.stats[i].parse_errors += 1
            self.links[i].counters.bad_data += 1
            log.debug("vehicle %d: undecodable datagram from %s:%d (%s)", i, *addr, exc)
            parser.buf = bytearray()
            parser.buf_index = 0
            return
        link, enc = self.links[i], self.encoders[i]
        for msg in msgs:
            if msg.get_type() == "BAD_DATA" and "signature" in str(getattr(msg, "reason", "")):
                link.counters.signature_rejected += 1  # unsigned, another key, or replayed
                continue
            if self.signing[i].active and msg.get_type() != "BAD_DATA":
                if msg.get_signed():
                    link.counters.signed += 1
                else:
                    link.counters.unsigned_accepted += 1
            if msg.get_type() == "SETUP_SIGNING":
                if msg.target_system in (0, link.sysid):
                    ok = self.signing[i].setup(msg)
                    log.info(
                        "vehicle %d: SETUP_SIGNING from %s:%d %s", i, *addr,
                        "applied" if ok else "refused",
                    )  # fmt: skip
                continue
            try:
                replies = link.handle(msg, self.phys.t_s, self.snapshot)
            except (ValueError, OverflowError, TypeError, struct_error) as exc:
                # Decodable but absurd field values from the peer: count, drop, keep serving.
                link.counters.bad_data += 1
                log.warning(
                    "vehicle %d: dropped a %s from %s:%d (%s)", i, msg.get_type(), *addr, exc
                )
                continue
            for reply in replies:
                if reply.get_type() == "COMMAND_ACK" and self.faults.drops_ack(reply.command):
                    continue
                if self.faults.drops_first(i, reply.get_type()):
                    continue
                enc.send(reply)
                self.messages_sent += 1

    # ------------------------------------------------------------- sending
    def send_raw(self, i: int, buf: bytes) -> None:
        for w in self._tcp_writers[i]:
            if not w.is_closing():
                w.write(buf)  # TCP: reliable, no emulated loss or latency
        for dest in self._destinations(i):
            if self.faults.drop_out():
                self._dropped_out = True
                continue
            if self.faults.delays:
                self._delay(False, i, buf, dest)
            else:
                self._sendto(i, buf, dest)

    def _sendto(self, i: int, buf: bytes, dest: Addr) -> None:
        t = self._transports[i]
        if t is None or t.is_closing():
            return
        t.sendto(buf, dest)
        self.stats[i].tx_datagrams += 1

    def _destinations(self, i: int) -> list[Addr]:
        fixed = self._fixed[i]
        peers = self._peers[i]
        if not peers:
            return fixed
        now = self._wall()
        dests = list(fixed)
        stale = []
        for addr, seen in peers.items():
            if now - seen > PEER_TIMEOUT_S:
                stale.append(addr)
            elif addr not in fixed:
                dests.append(addr)
        for addr in stale:
            del peers[addr]
            gone = self._parsers[i].pop(addr, None)
            if gone is not None:
                self.signing[i].detach(gone)
        return dests

    def _delay(self, inbound: bool, i: int, data: bytes, addr: Addr) -> None:
        """Hold a datagram for the emulated latency + jitter, in order: a datagram never
        overtakes an earlier one on the same path, as on a telemetry radio (and on most IP
        paths). A reordering link would lose every overtaken MAVLink 2 signed frame, since
        signing refuses a timestamp older than the stream's last: with 50 ms of jitter on
        50 Hz telemetry, 41 % of the autopilot's frames, the armed HEARTBEAT among them."""
        self._delayed_seq += 1
        key = (inbound, i, addr)
        due = max(self.phys.t_s + self.faults.delay_s(), self._last_due.get(key, -math.inf))
        self._last_due[key] = due
        heapq.heappush(self._delayed, _Delayed(due, self._delayed_seq, inbound, i, data, addr))

    def _deliver_delayed(self) -> None:
        q = self._delayed
        while q and q[0].due_s <= self.phys.t_s:
            d = heapq.heappop(q)
            if d.inbound:
                self._receive(d.index, d.data, d.addr)
            else:
                self._sendto(d.index, d.data, d.addr)
        if len(self._last_due) > 256:  # e.g. garbage from many source ports: a past due is moot
            t = self.phys.t_s
            self._last_due = {k: due for k, due in self._last_due.items() if due > t}

    # ------------------------------------------------------------ the tick
    def snapshot(self, geodetic: bool = True) -> Snapshot:
        """Telemetry view of the fleet now (cached per physics step; geodetic when asked)."""
        snap = self._snap
        if snap is not None and snap.t_s == self.phys.t_s:
            if geodetic and snap.lat is None:
                snap.lat, snap.lon, snap.alt = ned_to_geodetic(self.layout, snap.pos)
            return snap
        ph = self.phys
        roll, pitch = ph.attitude()
        # the estimate (what the autopilot reports and flies on): the truth plus the
        # estimator's error and the fault option's drift (_control_step adds them up)
        pos = ph.pos + ph.pos_err
        vel = ph.vel + ph.vel_err
        snap = Snapshot(
            ph.t_s,
            self._unix_epoch_s,
            pos,
            vel,
            roll,
            pitch,
            ph.yaw.copy(),
            ph.yaw_rate.copy(),
        )
        if geodetic:
            snap.lat, snap.lon, snap.alt = ned_to_geodetic(self.layout, pos)
        self._snap = snap
        return snap

    def advance(self, target_s: float) -> None:
        """Step physics and autopilots in fixed steps up to ``target_s`` (simulated).

        Telemetry falling due and delayed datagrams are handled between the steps, at their own
        simulated time, so a tick that covers many steps (high speed-up, a busy machine) still
        streams at the right simulated rates and delivers at the right simulated latency.
        """
        dt, ph = self._dt, self.phys
        ctrl_dt = dt * self._ctrl_every
        schedule = self.schedule
        ls = self.lockstep
        while ph.t_s + dt <= target_s + 1e-12:
            if schedule.next_deadline() <= ph.t_s + tm.DUE_TOLERANCE_S:
                self.emit_telemetry()
            if ls is not None and ph.t_s + dt > ls.horizon_s() + 1e-9:
                return  # a member has not answered the position it was just sent
            if self._delayed and self._delayed[0].due_s <= ph.t_s:
                self._deliver_delayed()
            if self._steps % self._ctrl_every == 0:
                self._control_step(ctrl_dt)
            if self.controller is None:
                ph.step(dt)
            else:
                ph.step_thrust(self.controller.thrust(dt), dt)
            self._steps += 1
            # Keep t_s an exact multiple of dt, whatever the rounding of the sums.
            ph.t_s = self._steps * dt

    def write_truth(self, path: Path) -> None:
        """The true positions recorded (--truth-out) as .npz: t_s (T,), lat_deg, lon_deg,
        alt_m (T, N) in the vehicles' order (sysid - 1)."""
        rows = self._truth
        n = len(self.links)
        np.savez(
            path,
            t_s=np.array([r[0] for r in rows], dtype=float),
            lat_deg=np.array([r[1] for r in rows], dtype=float).reshape(len(rows), n),
            lon_deg=np.array([r[2] for r in rows], dtype=float).reshape(len(rows), n),
            alt_m=np.array([r[3] for r in rows], dtype=float).reshape(len(rows), n),
        )

    def _control_step(self, ctrl_dt: float) -> None:
        """Autopilot state machines, their events, and the slow processes (50 Hz)."""
        ph, now = self.phys, self.phys.t_s
        if self.cfg.truth_out is not None and self._ctrl_steps % self._truth_every == 0:
            lat, lon, alt = ned_to_geodetic(self.layout, ph.pos)
            self._truth.append((now, lat, lon, alt))
        self._ctrl_steps += 1
        for link in self.links:
            veh = link.vehicle
            veh.update(now)
            if veh.events:
                for msg in link.event_messages(veh.drain_events(), self.snapshot):
                    self.encoders[link.index].send(msg)
                    self.messages_sent += 1
            if self.controller is not None:
                self.controller.load(link.index, veh.params)
        self.faults.advance(ctrl_dt)
        if self.cfg.faults.any_wind:
            ph.wind[:] = self.faults.wind()
        drift = self.cfg.faults.pos_drift_m > 0
        if self.estimator is not None:
            self.estimator.advance(ctrl_dt)
            ph.pos_err[:] = self.estimator.pos_err
            ph.vel_err[:] = self.estimator.vel_err
        elif drift:
            ph.pos_err[:] = 0.0
            ph.vel_err[:] = 0.0
        if drift:
            # an estimate's drift is the estimate's: the autopilot flies on it, so the vehicle
            # holds its reported position and the truth wanders (as on PX4, whose EKF drifts)
            ph.pos_err += self.faults.pos_error
            ph.vel_err += self.faults.vel_error

    def emit_telemetry(self) -> None:
        rows, cols = self.schedule.due(self.phys.t_s)
        if rows.size == 0:
            return
        snap = self.snapshot(geodetic=self.schedule.needs_geodetic(cols))
        links, encs, ls = self.links, self.encoders, self.lockstep
        for i, j in zip(rows.tolist(), cols.tolist(), strict=True):
            msg = tm.BUILDERS[tm.STREAM_IDS[j]](links[i], snap)
            if msg is not None:
                self._dropped_out = False
                encs[i].send(msg)
                self.messages_sent += 1
                # a question lost to emulated loss is no question: the controller misses that
                # step, as it would a lost packet, and time goes on instead of waiting the
                # wall-clock bound for an answer that cannot come
                if ls is not None and j == _LOCAL_POSITION_COLUMN and not self._dropped_out:
                    ls.asked(i, snap.time_boot_ms)

    async def _run(self) -> None:
        clock = self.clock
        clock.anchor(self.phys.t_s)
        self._run_wall0 = self._wall()
        while not self._closed.is_set():
            if self.lockstep is not None and self.lockstep.any_member:
                await self._lockstep_tick()
                continue
            target = clock.target_s()
            if target - self.phys.t_s > MAX_CATCH_UP_S:
                target = self.phys.t_s + MAX_CATCH_UP_S
                clock.slip(target)
            self.advance(target)
            self._deliver_delayed()
            self.emit_telemetry()
            self.ticks += 1
            nxt = min(
                self.schedule.next_deadline(),
                self.phys.t_s + self._dt * self._ctrl_every,
                self._delayed[0].due_s if self._delayed else math.inf,
            )
            # State changes only at physics steps: never wake more often than one step.
            await asyncio.sleep(max(clock.wall_delay_s(nxt), MIN_SLEEP_S, self._dt / clock.speedup))

    async def _lockstep_tick(self) -> None:
        """One lockstep tick: step up to the ceiling or the first open question, then wait
        (bounded) for the answers that hold the next step."""
        ls, clock, ph = self.lockstep, self.clock, self.phys
        assert ls is not None
        unbounded = math.isinf(self.cfg.speedup)
        target = ph.t_s + MAX_CATCH_UP_S if unbounded else clock.target_s()
        t_before = ph.t_s
        self.advance(min(target, ph.t_s + MAX_CATCH_UP_S))
        self._deliver_delayed()
        self.emit_telemetry()
        self.ticks += 1
        blocked = ls.blocking(ph.t_s + self._dt)
        if blocked:
            ls.waits += 1
            wall0 = self._wall()
            while blocked and not self._closed.is_set():
                left = self.cfg.lockstep_wait_s - (self._wall() - wall0)
                if left <= 0:
                    log.warning(
                        "lockstep: no answer from vehicle(s) %s for %.2f wall s at t=%.3f s: "
                        "stepping on without them",
                        ", ".join(str(i) for i in blocked), self.cfg.lockstep_wait_s, ph.t_s,
                    )  # fmt: skip
                    ls.give_up(blocked)
                    break
                self._answer.clear()
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(min(left, 0.1)):
                        await self._answer.wait()
                blocked = ls.blocking(ph.t_s + self._dt)
            # the ceiling counts from here: a wait is not made up for by a burst
            ls.wait_wall_s += self._wall() - wall0
            clock.anchor(ph.t_s)
        elif unbounded:
            await asyncio.sleep(0)  # let the sockets in
        elif ph.t_s == t_before or clock.target_s() < ph.t_s + self._dt:
            nxt = ph.t_s + self._dt
            await asyncio.sleep(max(clock.wall_delay_s(nxt), MIN_SLEEP_S / 2))
        else:
            await asyncio.sleep(0)

    def stats_dict(self) -> dict[str, object]:
        """The run's counters (what ``--stats-out`` writes)."""
        wall = self._wall() - self._run_wall0 if self._run_wall0 is not None else 0.0
        out: dict[str, object] = {
            "sim_s": self.phys.t_s,
            "wall_s": wall,
            "speedup_achieved": self.phys.t_s / wall if wall > 0 else None,
            "speedup_ceiling": None if math.isinf(self.cfg.speedup) else self.cfg.speedup,
            "clock_slipped_s": self.clock.slipped_s,
            "lockstep": None if self.lockstep is None else self.lockstep.summary(),
            "signing": {
                vid: {
                    "active": self.signing[i].active,
                    "signed": link.counters.signed,
                    "unsigned_accepted": link.counters.unsigned_accepted,
                    "signature_rejected": link.counters.signature_rejected,
                }
                for i, (vid, link) in enumerate(zip(self.cfg.ids, self.links, strict=True))
            },
        }
        return out

    async def _report_stats(self) -> None:
        while not self._closed.is_set():
            await asyncio.sleep(self.cfg.stats_s)
            self.log_summary()

    def log_summary(self) -> None:
        for i, (link, st) in enumerate(zip(self.links, self.stats, strict=True)):
            log.info(
                "vehicle %d (sysid %d): rx_datagrams=%d tx_datagrams=%d tx_errors=%d %s",
                i,
                link.sysid,
                st.rx_datagrams,
                st.tx_datagrams,
                st.tx_errors,
                link.counters.summary(),
            )
        f = self.faults
        if f.cfg.loss > 0 or f.cfg.drop_ack or f.cfg.drop_first:
            log.info(
                "faults: dropped %d inbound, %d outbound datagrams, withheld %d COMMAND_ACKs "
                "and %d first replies", f.dropped_in, f.dropped_out, f.dropped_acks,
                f.dropped_firsts,
            )  # fmt: skip
        if self.clock.slipped_s > 0 and self.lockstep is None:
            log.warning("simulated clock fell behind real time by %.2f s", self.clock.slipped_s)
        if self.lockstep is not None:
            log.info("lockstep: %s", self.lockstep.summary())
        if self._run_wall0 is not None:
            wall = self._wall() - self._run_wall0
            if wall > 0:
                log.info(
                    "simulated %.2f s in %.2f wall s: %.3f x real time (speedup %g)",
                    self.phys.t_s,
                    wall,
                    self.phys.t_s / wall,
                    self.cfg.speedup,
                )
