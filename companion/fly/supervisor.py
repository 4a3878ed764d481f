"""`iapf run`'s and `iapf fly`'s supervisor: child processes, live progress, the run folder,
orderly shutdown.

The vehicles are the sim_bridge emulator (``sim="emulator"``), real firmware, one ArduCopter
SITL or PX4 SIH process per vehicle at its mission start (``companion.fly.sitl``), or a fleet's
own autopilots (``sim="fleet"``, `iapf fly`: ``connect_urls`` from the fleet file). Stop order,
also on Ctrl-C and errors: companions (each holds its vehicle), then the vehicles, then the broker.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import os
import shutil
import signal
import socket
import sys
import termios
import time
import tty
from collections.abc import Coroutine, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Literal

import aiomqtt
import numpy as np
from rich.console import Console
from rich.live import Live
from rich.table import Table
from rich.text import Text

from companion.core.params import control_params
from companion.errors import MalformedMessage, PeerError, UsageError
from companion.fly import sitl
from companion.fly.merge import companion_outcome, flight_stats, merge_logs, read_events
from companion.fly.operator import KEYS, key_help, operator_command, send_command
from companion.fly.parent import PARENT_PID_ENV
from companion.fly.verdict import swarm_verdict
from companion.mavlink.signing import write_new_key
from companion.mission import Mission
from companion.security import envelope
from companion.security.config import BrokerOptions, bus_auth, listener_auth, resolve
from companion.security.envelope import BusAuth, Signer
from companion.security.keys import OPERATOR, SWARM_KEYS, generate
from companion.swarm import codec
from companion.swarm.codec import StateMsg, StatusMsg
from companion.swarm.topics import Topics
from companion.swarm.url import ENV_PASSWORD, ENV_USERNAME, BrokerUrl, client_id

log = logging.getLogger(__name__)

SimKind = Literal["emulator", "arducopter", "px4", "fleet"]
RUN_RECORD = "run.json"  # in the run folder: how it was made, read back by `iapf report`
MISSION_COPY = "mission.yaml"  # in the run folder: the mission file that was flown
#: niceness added to the companions beside a free-running emulator (Child, run)
COMPANION_NICE = 10
EMULATOR_STATS = "emulator_stats.json"  # in the run folder: the emulator's clock and lockstep
# in the run folder: the emulator's true positions (sim_bridge --truth-out; report.writer reads it)
TRUTH = "truth.npz"
#: in the run folder: the emulator's vehicles, origin and starts of the resolved mission (a
#: lattice file lists only its leader; the emulator reads the vehicles from this one)
EMULATOR_VEHICLES = "emulator_vehicles.yaml"
#: why the live view's keys send nothing to a signed swarm without the operator's key
UNSIGNED_REFUSED = (
    "the swarm is signed and no operator key was given (--keys DIR or --operator-key FILE)"
)
MAVLINK_KEY_SUFFIX = ".mavlink.key"  # RUN/keys/<id>.mavlink.key: an emulated vehicle's key
#: why the keys send nothing unsigned before a vehicle is heard: until then nobody can tell
#: whether the swarm is signed (an unsigned command to a signed swarm is dropped by every
#: vehicle, and "sent" would be a lie)
SWARM_UNHEARD = "no vehicle heard on the bus yet (is the swarm signed?); press again"
#: why --link mavsdk flies unsigned MAVLink
MAVSDK_UNSIGNED = "--link mavsdk cannot sign (MAVSDK's Python binding has no signing API)"


@dataclass(frozen=True, slots=True)
class RunOptions:
    mission_path: Path
    out_dir: Path
    speedup: float = 1.0
    broker: str | None = None
    autopilot: Literal["px4", "ardupilot"] = "px4"
    escape: Literal["none", "rotating"] = "rotating"
    link: Literal["pymavlink", "mavsdk"] = "pymavlink"
    rate_hz: float = 25.0
    state_hz: float = 10.0
    base_port: int | None = None
    plots: bool = True
    timeout_s: float | None = None
    ready_timeout_s: float = 60.0
    gcs_port: int | None = None
    raise_limits: bool = True
    sim: SimKind = "emulator"
    firmware: sitl.Firmware | None = None  # for sim arducopter / px4
    sitl_instance_base: int = 0
    fidelity: Literal["firmware", "ideal"] = "firmware"  # the emulator's
    seed: int = 0  # the emulator's random draws
    sitl_ready_timeout_s: float = 150.0
    emulator_faults: tuple[str, ...] = ()  # iapf emulate's fault options, e.g. --latency-ms 250
    # swarm security: sign with the keys in keys_dir (None: fresh ones in out_dir/keys), or not
    insecure: bool = False
    keys_dir: Path | None = None
    broker_options: BrokerOptions = BrokerOptions()
    connect_urls: Mapping[str, str] | None = None  # sim "fleet": each vehicle's autopilot link
    no_arm: bool = False  # companions wait for a pilot to arm and take off
    producer: str = "iapf run"
    record: Mapping[str, Any] = field(default_factory=dict)  # more for run.json and summary
    gcs: str | None = None  # every companion forwards its autopilot's MAVLink there (udpout)
    lockstep: bool = False  # the emulator and the companions in lockstep (docs/emulator.md)
    # MAVLink 2 signing: sim "fleet": each vehicle's key file (missing: unsigned) and those to
    # provision over SETUP_SIGNING first; the emulator gets fresh keys unless ``insecure``
    signing_keys: Mapping[str, Path] = field(default_factory=dict)
    provision_signing: frozenset[str] = frozenset()


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def free_udp_base(count: int) -> int:
    """A base port with base..base+count-1 free for UDP on 127.0.0.1."""
    for _ in range(100):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s0:
            s0.bind(("127.0.0.1", 0))
            base = int(s0.getsockname()[1])
        if base + count >= 65535:
            continue
        socks: list[socket.socket] = []
        try:
            for i in range(count):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + i))
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
        return base
    raise UsageError(f"no run of {count} free UDP ports on 127.0.0.1")


def _emulator_vehicles(mission: Mission) -> str:
    """The part of the resolved mission that sim_bridge --mission reads, as YAML (JSON is YAML):
    the origin and every vehicle's id and start, the generated lattice followers included."""
    doc = {
        "origin": mission.origin.model_dump(),
        "vehicles": [{"id": v.id, "start_m": list(v.start_m)} for v in mission.vehicles],
    }
    return json.dumps(doc, indent=1) + "\n"


def bus_security_counters(vehicle_dirs: dict[str, Path]) -> dict[str, Any]:
    """Per vehicle: whether its bus was signed, and the messages it dropped by reason (from
    its end event), so an attack on the bus shows in summary.json."""
    out: dict[str, Any] = {}
    for vid, d in vehicle_dirs.items():
        events = read_events(d) if (d / "events.jsonl").exists() else []
        start = next((e for e in events if e.get("event") == "start"), {})
        end = next((e for e in reversed(events) if e.get("event") == "end"), {})
        counters = end.get("counters")
        bus = counters.get("bus") or {} if isinstance(counters, dict) else {}
        dropped = {
            k[len("dropped_") :]: v for k, v in bus.items() if k.startswith("dropped_") and v
        }
        out[vid] = {"signed": start.get("signed"), "malformed": bus.get("malformed"),
                    "dropped": dropped}  # fmt: skip
    return out


class Child:
    """One child process, its log file, and a READY wait on its stdout."""

    def __init__(
        self,
        name: str,
        argv: list[str],
        log_path: Path,
        env: dict[str, str] | None = None,
        *,
        nice: int = 0,
    ) -> None:
        self.name = name
        self.argv = argv
        self.env = env
        self.nice = nice  # added to its scheduling niceness (lower priority)
        self.log_path = log_path
        self.proc: asyncio.subprocess.Process | None = None
        self._log: IO[bytes] | None = None
        self._pump: asyncio.Task[None] | None = None

    async def start(self, pumps: asyncio.TaskGroup, *, wait_ready_s: float | None) -> None:
        """Start the process; its stdout goes on being copied to the log in ``pumps``."""
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = self.log_path.open("wb")
        self.proc = await asyncio.create_subprocess_exec(
            *self.argv,
            stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.PIPE,
            stderr=self._log,
            start_new_session=True,  # Ctrl-C in the terminal goes to us; we stop the children
            # they die with us, even on SIGKILL: the kernel's parent-death signal, and their
            # own watch of their parent (PARENT_PID_ENV) where that is not available
            preexec_fn=sitl.child_preexec(self.nice),
            env={**(self.env or os.environ), PARENT_PID_ENV: str(os.getpid())},
        )
        if wait_ready_s is not None:
            assert self.proc.stdout is not None
            try:
                async with asyncio.timeout(wait_ready_s):
                    while True:
                        line = await self.proc.stdout.readline()
                        if not line:
                            rc = await self.proc.wait()
                            raise UsageError(
                                f"{self.name} exited with status {rc} before READY "
                                f"(see {self.log_path})"
                            )
                        self._log.write(line)
                        if line.strip() == b"READY":
                            self._log.flush()  # what it said starting up, readable at once
                            break
            except TimeoutError:
                raise UsageError(
                    f"{self.name} did not print READY within {wait_ready_s:g} s "
                    f"(see {self.log_path})"
                ) from None
        self._pump = pumps.create_task(self._drain())

    async def _drain(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None and self._log is not None
        while chunk := await self.proc.stdout.read(65536):
            self._log.write(chunk)

    @property
    def returncode(self) -> int | None:
        return None if self.proc is None else self.proc.returncode

    async def wait(self) -> int:
        assert self.proc is not None
        return await self.proc.wait()

    def signal(self, sig: int) -> None:
        if self.proc is not None and self.proc.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(sig)

    async def stop(self, grace_s: float) -> int | None:
        """SIGTERM, then SIGKILL after ``grace_s``."""
        if self.proc is None:
            return None
        self.signal(signal.SIGTERM)
        try:
            async with asyncio.timeout(grace_s):
                await self.proc.wait()
        except TimeoutError:
            self.signal(signal.SIGKILL)
            await self.proc.wait()
        if self._pump is not None:
            await self._pump  # ends at EOF: the process is gone
        if self._log is not None:
            self._log.close()
        return self.proc.returncode


#: `iapf run`'s live view takes at most one state per vehicle this often [wall s]
STATE_VIEW_S = 0.2


class Progress:
    """The swarm as seen on the bus: latest state and status of every vehicle."""

    def __init__(self, mission: Mission, state_every_s: float = 0.0) -> None:
        """``state_every_s``: take at most one state per vehicle this often [wall s] (a view
        that only shows them; `iapf monitor` records every one)."""
        self.mission = mission
        self.state_every_s = state_every_s
        self.params = control_params(mission)
        self.states: dict[str, StateMsg] = {}
        self.statuses: dict[str, StatusMsg] = {}
        self.d0: float | None = None
        self.broker_url = ""  # shown in the table's title
        self.keys = ""  # the live view's keys, shown under the table when they work
        self.note = ""  # what the last key did
        self._state_wall: dict[str, float] = {}  # when each vehicle's shown state came

    auth: BusAuth | None = None  # set: only messages signed by their vehicle are shown
    signed_seen = False  # a signed message was heard: the swarm is signed
    broker_error: str | None = None  # why the view cannot reach the broker (None: it can)

    def _load(self, topic: str, vid: str, payload: bytes, kind: str) -> dict[str, Any]:
        if self.auth is None:
            body, signature = envelope.split(payload)
            self.signed_seen = self.signed_seen or signature is not None
            return codec.load(body, kind)
        return self.auth.verifier.open(topic, vid, payload, kind)

    def on_message(self, topics: Topics, topic: str, payload: bytes) -> tuple[str, str] | None:
        parsed = topics.parse(topic)
        if parsed is None or not payload or parsed[0] not in self.mission.vehicle_ids:
            return None
        vid, kind = parsed
        try:
            if kind == "state":
                # `iapf run`'s table shows 4 times a second: most of the 10 Hz states are not
                # looked at, and their signature checks were half of its CPU (a state counts
                # only after its check, so forged ones cannot crowd out the real ones)
                now = time.monotonic()
                if now - self._state_wall.get(vid, -math.inf) < self.state_every_s:
                    return None
                self.states[vid] = codec.state_from(self._load(topic, vid, payload, "state"))
                self._state_wall[vid] = now
            elif kind == "status":
                prev = self.statuses.get(vid)
                st = codec.status_from(self._load(topic, vid, payload, "status"))
                if not st.online and prev is not None and prev.detail.startswith("exited"):
                    return None  # a last-will racing a clean exit
                self.statuses[vid] = st
                if prev is None or prev.phase != st.phase or prev.online != st.online:
                    return (vid, st.phase if st.online else f"offline ({st.detail})")
        except MalformedMessage:
            return None
        return None

    def table(self, wall_s: float) -> Table:
        ids = self.mission.vehicle_ids
        lead = self.mission.leader_index
        target = np.asarray(self.mission.target_m)
        lead_state = self.states.get(ids[lead])
        broker = self.broker_url or "-"
        if self.broker_error is not None:
            broker += f" (unreachable: {self.broker_error})"
        title = f"{self.mission.name}  broker {broker}  t = {wall_s:5.1f} s (wall)"
        if lead_state is not None:
            d = float(np.linalg.norm(np.asarray(lead_state.q_m) - target))
            if self.d0 is None and lead_state.phase == "go":
                self.d0 = d
            if self.d0:
                pct = 100.0 * max(0.0, 1.0 - d / self.d0)
                title += f"   leader to target: {d:6.1f} m ({pct:3.0f} %)"
        caption = "   ".join(x for x in (self.keys, self.note) if x) or None
        t = Table(
            title=title,
            title_justify="left",
            min_width=len(title),  # the title on one line
            caption=caption,
            caption_justify="left",
        )
        for col in ("vehicle", "phase", "x [m]", "y [m]", "z [m]", "|v| [m/s]", "slot err [m]"):
            # plain text: "[m]" would be read as markup and vanish; never wrapped
            t.add_column(Text(col), justify="right" if "[" in col else "left", min_width=len(col))
        for j, vid in enumerate(ids):
            st = self.states.get(vid)
            su = self.statuses.get(vid)
            phase = su.phase if su is not None else "-"
            if su is not None and not su.online:
                phase = f"offline ({su.detail})"
            if st is None:
                t.add_row(vid, phase, "-", "-", "-", "-", "-")
                continue
            err = "-"
            if j != lead and lead_state is not None:
                slot = np.asarray(lead_state.q_m) + self.params.offsets_m[j]
                err = f"{float(np.linalg.norm(np.asarray(st.q_m) - slot)):.2f}"
            q = st.q_m
            t.add_row(
                vid + (" (L)" if j == lead else ""),
                phase,
                f"{q[0]:.1f}",
                f"{q[1]:.1f}",
                f"{q[2]:.1f}",
                f"{float(np.linalg.norm(st.v_m_s)):.2f}",
                err,
            )
        return t


async def command_keys(
    fd: int | None, broker: BrokerUrl, progress: Progress, signer: Signer | None = None
) -> None:
    """The live view's keys (companion.fly.operator.KEYS) -> swarm commands to every vehicle
    of ``progress``'s mission; ``fd`` is the terminal (None: no keys, nothing to do). What a
    key did is shown under the table."""
    if fd is None:
        return
    pressed: asyncio.Queue[bytes] = asyncio.Queue()
    loop = asyncio.get_running_loop()
    saved = termios.tcgetattr(fd)
    tty.setcbreak(fd)  # one key at a time, no echo; Ctrl-C still signals
    loop.add_reader(fd, lambda: pressed.put_nowait(os.read(fd, 32)))
    progress.keys = key_help()
    try:
        while True:
            for key in (await pressed.get()).decode(errors="replace").lower():
                cmd = KEYS.get(key)
                if cmd is None:
                    continue
                if signer is None and (progress.signed_seen or progress.auth is not None):
                    progress.note = f"[{key}] {cmd} NOT sent: {UNSIGNED_REFUSED}"
                    log.warning("live view: %s", progress.note)
                    continue
                if signer is None and not (progress.statuses or progress.states):
                    progress.note = f"[{key}] {cmd} NOT sent: {SWARM_UNHEARD}"
                    log.warning("live view: %s", progress.note)
                    continue
                progress.note = f"[{key}] sending {cmd}..."
                try:
                    await send_command(
                        broker,
                        progress.mission.name,
                        operator_command(cmd, signed=signer is not None),
                        signer=signer,
                    )
                    progress.note = f"[{key}] {cmd} sent to every vehicle"
                except PeerError as exc:
                    progress.note = f"[{key}] {cmd} NOT sent: {exc}"
                log.warning("live view: %s", progress.note)
    finally:
        loop.remove_reader(fd)
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)


class Supervisor:
    def __init__(self, mission: Mission, opts: RunOptions) -> None:
        self.mission = mission
        self.opts = opts
        self.console = Console(stderr=False, highlight=False)
        self.progress = Progress(mission, state_every_s=STATE_VIEW_S)
        self.interrupted = False

    async def run(self) -> int:
        opts, mission = self.opts, self.mission
        out = opts.out_dir
        out.mkdir(parents=True, exist_ok=True)
        self._record_run()
        t_start = time.perf_counter()
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()

        children: list[Child] = []
        companions: list[Child] = []

        def on_signal() -> None:
            if stop.is_set():
                # the second Ctrl-C: each companion hands its vehicle to the autopilot's hold
                # at once instead of stopping it under the law first
                for c in companions:
                    c.signal(signal.SIGTERM)
            self.interrupted = True
            stop.set()

        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, on_signal)
        try:
            async with asyncio.TaskGroup() as pumps:
                rcs = await self._start_and_supervise(pumps, children, companions, stop, t_start)
        except BaseExceptionGroup as eg:
            if len(eg.exceptions) == 1:
                raise eg.exceptions[0] from None  # e.g. UsageError: a child never became ready
            raise
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)
        wall = time.perf_counter() - t_start
        vdirs = {vid: out / "vehicles" / vid for vid in mission.vehicle_ids}
        return self._report(vdirs, rcs, wall)

    async def _start_and_supervise(
        self,
        pumps: asyncio.TaskGroup,
        children: list[Child],
        companions: list[Child],
        stop: asyncio.Event,
        t_start: float,
    ) -> dict[str, int | None]:
        opts, mission = self.opts, self.mission
        out = opts.out_dir
        py = sys.executable
        stack = contextlib.AsyncExitStack()  # the SITL fleet: stopped after the companions
        security = self._security_argv()
        signing = self._mavlink_signing()
        try:
            if opts.broker is None:
                port = free_tcp_port()
                broker_url = f"mqtt://127.0.0.1:{port}"
                broker = Child(
                    "broker",
                    [py, "-m", "companion.swarm.broker", "--port", str(port)],
                    out / "broker.log",
                )
                await broker.start(pumps, wait_ready_s=opts.ready_timeout_s)
                children.append(broker)
            else:
                broker_url = opts.broker
            if opts.sim == "emulator":
                urls = await self._start_emulator(pumps, children, signing)
            elif opts.sim == "fleet":
                assert opts.connect_urls is not None
                urls = dict(opts.connect_urls)
            else:
                fleet = await stack.enter_async_context(self._sitl_fleet())
                if not await self._until_stopped(self._wait_sitl(fleet), stop):
                    return dict.fromkeys(mission.vehicle_ids, None)
                urls = fleet.connect_urls
            vdirs = {vid: out / "vehicles" / vid for vid in mission.vehicle_ids}
            for vid in mission.vehicle_ids:
                argv = [
                    py, "-m", "companion", "companion",
                    "--mission", str(opts.mission_path),
                    "--vehicle", vid,
                    "--connect", urls[vid],
                    "--broker", self._broker_arg(broker_url),
                    "--link", opts.link,
                    "--log", str(vdirs[vid]),
                    "--rate", f"{opts.rate_hz:g}",
                    "--state-rate", f"{opts.state_hz:g}",
                    "--escape", opts.escape,
                    *(["--raise-limits"] if opts.raise_limits else []),
                    *security,
                    *(["--signing-key", str(signing[vid])] if vid in signing else []),
                    *(["--provision-signing"] if vid in opts.provision_signing else []),
                    *(["--no-arm"] if opts.no_arm else []),
                    *(["--gcs", opts.gcs] if opts.gcs else []),
                    *(["--lockstep"] if opts.lockstep else []),
                ]  # fmt: skip
                # The emulator stands for autopilots with processors of their own: on its
                # free-running clock a machine the companions saturate must slow them (missed
                # ticks, counted), not the autopilots' clock it shares out as one process
                nice = COMPANION_NICE if opts.sim == "emulator" and not opts.lockstep else 0
                c = Child(vid, argv, vdirs[vid] / "companion.log", env=self._child_env, nice=nice)
                await c.start(pumps, wait_ready_s=None)
                companions.append(c)
            return await self._supervise(companions, broker_url, stop, t_start)
        finally:
            for c in companions:
                c.signal(signal.SIGTERM)
            await asyncio.gather(*(c.stop(15.0) for c in companions))
            try:
                await stack.aclose()
            finally:
                for c in reversed(children):
                    await c.stop(5.0)

    def _mavlink_signing(self) -> dict[str, Path]:
        """Each vehicle's MAVLink 2 signing key file (a vehicle not in it flies unsigned): the
        fleet's, or for the emulator a fresh key per vehicle in RUN/keys/ID.mavlink.key, the
        emulator's vehicles set up with them (none with ``insecure``, or with --link mavsdk,
        which cannot sign). SITL firmware flies unsigned."""
        opts = self.opts
        if opts.sim == "fleet":
            return dict(opts.signing_keys)
        if opts.sim == "emulator" and not opts.insecure and opts.link == "mavsdk":
            self.console.print(
                f"[yellow]warning:[/] MAVLink unsigned: {MAVSDK_UNSIGNED}; the emulated "
                "vehicles take commands from anyone who reaches their ports",
                soft_wrap=True,
            )
        keys = opts.out_dir / "keys"
        out: dict[str, Path] = {}
        for vid in self._signed_vehicles():
            keys.mkdir(parents=True, exist_ok=True)
            path = keys / f"{vid}{MAVLINK_KEY_SUFFIX}"
            path.unlink(missing_ok=True)  # a run folder flown again: fresh keys
            write_new_key(path)
            out[vid] = path
        return out

    def _signed_vehicles(self) -> list[str]:
        """The vehicles whose MAVLink is signed in this run (for run.json)."""
        opts = self.opts
        if opts.sim == "fleet":
            return sorted(opts.signing_keys)
        signs = opts.sim == "emulator" and not opts.insecure and opts.link != "mavsdk"
        return list(self.mission.vehicle_ids) if signs else []

    async def _start_emulator(
        self, pumps: asyncio.TaskGroup, children: list[Child], signing: Mapping[str, Path]
    ) -> dict[str, str]:
        """Start sim_bridge with the mission's vehicles (those in ``signing`` set up with their
        MAVLink 2 key); each vehicle's connect URL."""
        opts, mission = self.opts, self.mission
        base = opts.base_port or free_udp_base(len(mission.vehicles))
        vehicles = opts.out_dir / EMULATOR_VEHICLES
        vehicles.write_text(_emulator_vehicles(mission))
        emu = Child(
            "emulator",
            [
                sys.executable, "-m", "sim_bridge",
                "--mission", str(vehicles),
                "--base-port", str(base),
                "--autopilot", opts.autopilot,
                "--speedup", "max" if math.isinf(opts.speedup) else f"{opts.speedup:g}",
                "--fidelity", opts.fidelity,
                "--seed", str(opts.seed),
                "--stats-out", str(opts.out_dir / EMULATOR_STATS),
                "--truth-out", str(opts.out_dir / TRUTH),
                *(["--lockstep"] if opts.lockstep else []),
                *(["--gcs-port", str(opts.gcs_port)] if opts.gcs_port else []),
                *opts.emulator_faults,
                *(a for vid, key in signing.items() for a in ("--signing-key", f"{vid}={key}")),
            ],
            opts.out_dir / "emulator.log",
        )  # fmt: skip
        await emu.start(pumps, wait_ready_s=opts.ready_timeout_s)
        children.append(emu)
        return {vid: f"udpin://127.0.0.1:{base + i}" for i, vid in enumerate(mission.vehicle_ids)}

    def _sitl_fleet(self) -> sitl.SitlFleet:
        """The SITL instances of this run, in fresh folders RUN/sitl/i<k>/ (not started yet)."""
        opts = self.opts
        assert opts.firmware is not None and opts.sim != "emulator"
        sitl_dir = opts.out_dir / "sitl"
        shutil.rmtree(sitl_dir, ignore_errors=True)  # parameters persist: start from defaults
        specs = sitl.plan_instances(
            opts.firmware,
            self.mission,
            sitl_dir,
            instance_base=opts.sitl_instance_base,
            start_time_s=sitl.next_start_second(),
        )
        last = specs[-1].instance
        self.console.print(
            f"starting {len(specs)} {opts.sim} SITL instances "
            f"{opts.sitl_instance_base}..{last} ({opts.firmware.binary}) in {sitl_dir}/",
            soft_wrap=True,
        )
        return sitl.SitlFleet(specs)

    async def _wait_sitl(self, fleet: sitl.SitlFleet) -> None:
        t0 = time.perf_counter()
        results = await fleet.wait_ready(until="armable", timeout_s=self.opts.sitl_ready_timeout_s)
        self.console.print(f"SITL ready after {time.perf_counter() - t0:.1f} s (pre-arm good):")
        for spec in fleet.specs:
            r = results[spec.vehicle_id]
            off = sitl.distance_m(spec.home, r.position) if r.position else float("nan")
            self.console.print(
                f"  {spec.vehicle_id}: sysid {r.sysid}, {spec.connect_url}, "
                f"{off:.2f} m from its start, log {spec.log_path}",
                soft_wrap=True,
            )

    async def _until_stopped(self, work: Coroutine[Any, Any, None], stop: asyncio.Event) -> bool:
        """Run ``work`` unless ``stop`` comes first (then cancel it): True when it finished."""
        try:
            async with asyncio.TaskGroup() as tg:
                job = tg.create_task(work)
                stopped = tg.create_task(stop.wait())
                await asyncio.wait({job, stopped}, return_when=asyncio.FIRST_COMPLETED)
                job.cancel()
                stopped.cancel()
        except BaseExceptionGroup as eg:
            raise eg.exceptions[0] from None
        return not stop.is_set()

    def _record_run(self) -> None:
        """RUN/run.json (how this run was made) and RUN/mission.yaml (what was flown)."""
        opts, out = self.opts, self.opts.out_dir
        copy = out / MISSION_COPY
        with contextlib.suppress(shutil.SameFileError):
            shutil.copyfile(opts.mission_path, copy)
        record = {
            "producer": opts.producer,
            "mission": str(opts.mission_path.resolve()),
            "mission_copy": MISSION_COPY,
            "sim": opts.sim,
            "autopilot": opts.autopilot,
            "link": opts.link,
            "escape": opts.escape,
            "speedup": "max" if math.isinf(opts.speedup) else opts.speedup,
            "lockstep": opts.lockstep,
            "emulator_faults": list(opts.emulator_faults),
            "emulator_seed": opts.seed,
            "sitl_instance_base": opts.sitl_instance_base if opts.sim != "emulator" else None,
            "firmware": str(opts.firmware.binary) if opts.firmware else None,
            "mavlink_signing": self._signed_vehicles(),
            "started_unix_s": time.time(),
            **opts.record,
        }
        (out / RUN_RECORD).write_text(json.dumps(record, indent=2) + "\n")

    async def _supervise(
        self, companions: list[Child], broker_url: str, stop: asyncio.Event, t_start: float
    ) -> dict[str, int | None]:
        opts = self.opts
        limit = opts.timeout_s
        if limit is None:
            sim_s = self.mission.sim.t_max_s + 180.0
            # lockstep slows down on a busy machine (it never runs ahead): allow a third of
            # real time; free-running, the speed-up holds
            limit = 120.0 + (3.0 * sim_s if opts.lockstep else sim_s / opts.speedup)

        async def wait_children() -> None:
            for c in companions:
                await c.wait()

        self.progress.broker_url = broker_url
        self.console.print(f"swarm broker: {broker_url} (mission {self.mission.name})")
        live: Live | None = None
        if self.console.is_terminal:
            live = Live(self.progress.table(0.0), console=self.console, refresh_per_second=4)
            live.start()
        keys_fd = sys.stdin.fileno() if live is not None and sys.stdin.isatty() else None
        try:
            async with asyncio.TaskGroup() as tg:
                watcher = tg.create_task(self._watch(broker_url, live, t_start))
                keys = tg.create_task(self._keys(keys_fd, broker_url))
                children = tg.create_task(wait_children())
                stopped = tg.create_task(stop.wait())
                done, _ = await asyncio.wait(
                    {children, stopped}, timeout=limit, return_when=asyncio.FIRST_COMPLETED
                )
                if children not in done:
                    if not stop.is_set():
                        self.timed_out = True
                    why = "interrupted" if stop.is_set() else f"timeout after {limit:.0f} s"
                    self.console.print(
                        f"[yellow]{why}: stopping the formation, then every vehicle holds "
                        "(Ctrl-C again: hold at once)[/]"
                    )
                    for c in companions:
                        c.signal(signal.SIGTERM)
                    with contextlib.suppress(TimeoutError):
                        async with asyncio.timeout(20.0):
                            await children
                children.cancel()
                stopped.cancel()
                watcher.cancel()
                keys.cancel()
        finally:
            if live is not None:
                live.update(self.progress.table(time.perf_counter() - t_start))
                live.stop()
        return {c.name: c.returncode for c in companions}

    _child_env: dict[str, str] | None = None
    _keys_dir: Path | None = None  # the swarm's keys (operator.key signs the live view's keys)

    def _security_argv(self) -> list[str]:
        """The companions' security options; fresh keys in the run folder unless given. Broker
        credentials go to them in the environment, never on a command line."""
        opts = self.opts
        argv = opts.broker_options.argv()
        if opts.broker is not None:
            b = opts.broker_options.parse(opts.broker)
            if b.username is not None:
                self._child_env = {**os.environ, ENV_USERNAME: b.username,
                                   ENV_PASSWORD: b.password or ""}  # fmt: skip
        if opts.insecure:
            return [*argv, "--insecure"]
        keys = opts.keys_dir
        self._keys_dir = keys or opts.out_dir / "keys"
        if keys is None:
            keys = opts.out_dir / "keys"
            if keys.exists():
                shutil.rmtree(keys)  # a run folder flown again: its old keys are not reused
            generate(self.mission.vehicle_ids, keys, mission=self.mission.name)
        self.progress.auth = listener_auth(keys / SWARM_KEYS)
        return [*argv, "--keys", str(keys)]

    def _broker_arg(self, url: str) -> str:
        """``url`` as the companions get it: without credentials (they are in the env)."""
        return self.opts.broker_options.parse(url).public if self._child_env else url

    async def _keys(self, fd: int | None, broker_url: str) -> None:
        """The live view's keys, signed with the run's operator key on a signed bus."""
        signer = None
        if self._keys_dir is not None:
            auth = bus_auth(
                resolve(self._keys_dir, None, None, OPERATOR, False),
                OPERATOR,
                self.mission.vehicle_ids,
            )
            signer = None if auth is None else auth.signer
        await command_keys(fd, self.opts.broker_options.parse(broker_url), self.progress, signer)

    async def _watch(self, broker_url: str, live: Live | None, t_start: float) -> None:
        b = self.opts.broker_options.parse(broker_url)
        topics = Topics(self.mission.name)
        while True:
            try:
                async with aiomqtt.Client(
                    b.host, b.port, identifier=client_id("iapf-run", self.mission.name, "view"),
                    username=b.username, password=b.password, tls_context=b.tls_context(),
                ) as client:  # fmt: skip
                    await client.subscribe(topics.all_state, qos=0)
                    await client.subscribe(topics.all_status, qos=1)
                    self._broker_state(None, live, t_start)
                    last = 0.0
                    async for msg in client.messages:
                        payload = msg.payload if isinstance(msg.payload, bytes) else b""
                        change = self.progress.on_message(topics, str(msg.topic), payload)
                        now = time.perf_counter() - t_start
                        if change is not None and live is None:
                            self.console.print(f"{now:7.1f} s  {change[0]}: {change[1]}")
                        if live is not None and now - last > 0.25:
                            last = now
                            live.update(self.progress.table(now))
            except aiomqtt.MqttError as exc:
                self._broker_state(str(exc) or type(exc).__name__, live, t_start)
                await asyncio.sleep(0.5)

    def _broker_state(self, error: str | None, live: Live | None, t_start: float) -> None:
        """Say on screen when the swarm broker cannot be reached (and when it can again): the
        companions cannot arm without it, and their own words about it never reach the bus."""
        before, self.progress.broker_error = self.progress.broker_error, error
        if error is not None and error != before:
            self.console.print(
                f"[red]swarm broker {self.progress.broker_url} unreachable ({error})[/]: no "
                "vehicle arms until every companion is on the bus; retrying", soft_wrap=True
            )  # fmt: skip
        elif error is None and before is not None:
            self.console.print(f"swarm broker {self.progress.broker_url} connected")
        if live is not None:
            live.update(self.progress.table(time.perf_counter() - t_start))

    timed_out = False

    def stop_reason(self) -> str:
        """Why the run ended: "interrupted", "timeout", else the leader's outcome ("success"
        or its one-line reason) as its companion published it."""
        if self.interrupted:
            return "interrupted"
        if self.timed_out:
            return "timeout"
        lead = self.progress.statuses.get(self.mission.vehicle_ids[self.mission.leader_index])
        if lead is not None and lead.detail:
            return lead.detail.removeprefix("exited: ")
        return "companions exited"

    def _emulator_stats(self) -> dict[str, Any]:
        """The emulator's own counters for summary.json (``emulator``): simulated and wall
        time, achieved speed-up, lockstep waits and timeouts (a timeout: a companion that did
        not answer a step within the bound, and simulated time went on without it)."""
        path = self.opts.out_dir / EMULATOR_STATS
        if self.opts.sim != "emulator" or not path.exists():
            return {}
        try:
            stats = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            log.warning("%s: unreadable (%s)", path, exc)
            return {}
        lock = stats.get("lockstep") or {}
        if lock.get("timeouts_total"):
            self.console.print(
                f"[yellow]lockstep: {lock['timeouts_total']} step(s) went on without a "
                "companion's answer[/]"
            )
        return {"emulator": stats}

    def _truth(self) -> dict[str, Any]:
        if self.opts.sim != "emulator":
            return {}
        from companion.report.writer import truth_summary

        truth = truth_summary(self.mission, self.opts.out_dir / TRUTH)
        if truth and truth["truth"]["collisions"]:
            n = truth["truth"]["collisions"]
            self.console.print(f"[red]truth: {n} contact(s) in the true positions[/]")
        return truth

    def _report(self, vdirs: dict[str, Path], rcs: dict[str, int | None], wall: float) -> int:
        from companion.cli.simulate import succeeded, summary_table
        from companion.report.writer import write_report

        out = self.opts.out_dir
        mission = self.mission.with_escape(self.opts.escape)
        traj = merge_logs(mission, vdirs)
        for vid, rc in rcs.items():
            if rc not in (0, None):
                why = companion_outcome(vdirs[vid])
                self.console.print(
                    f"[red]{vid}: companion exited with status {rc}[/]"
                    + (f": {why}" if why else "")
                    + f" (log: {vdirs[vid] / 'companion.log'})",
                    soft_wrap=True,
                )
        if traj is None:
            verdict = "[bold yellow]interrupted[/]" if self.interrupted else "[bold red]FAILED[/]"
            self.console.print(f"{verdict}: the swarm never reached the go phase; logs in {out}/")
            return 130 if self.interrupted else 1
        summary = write_report(
            out,
            mission,
            traj,
            wall_time_s=wall,
            plots=self.opts.plots,
            producer=self.opts.producer,
            autopilot=self.opts.autopilot,
            sim=self.opts.sim,
            link=self.opts.link,
            speedup="max" if math.isinf(self.opts.speedup) else self.opts.speedup,
            lockstep=self.opts.lockstep,
            companion_exit_status=rcs,
            swarm_bus=bus_security_counters(vdirs),
            stop_reason=self.stop_reason(),
            **self.opts.record,
            **self._emulator_stats(),
            **self._truth(),
            **flight_stats(mission, vdirs),
            **swarm_verdict(mission, vdirs, traj),
        )
        self.console.print(summary_table(summary))
        ok = succeeded(summary) and all(rc == 0 for rc in rcs.values())
        verdict = "[bold green]success[/]" if ok else "[bold red]FAILED[/]"
        if self.interrupted:
            verdict = "[bold yellow]interrupted[/]"
        self.console.print(f"{verdict}; report in {out}/", soft_wrap=True)
        if self.interrupted:
            return 130
        return 0 if ok else 1
