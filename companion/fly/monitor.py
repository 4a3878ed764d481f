"""`iapf monitor`: the live view, keys and report of a swarm from its bus alone.

For companions that run on the vehicles' own computers: this laptop starts nothing. It
subscribes to every state and status of the mission, shows the table of `iapf run`, sends
the keys' commands, and records each vehicle's states (position, velocity, commanded
acceleration, phase, escape flag on the swarm clock) as RUN/vehicles/<id>/samples.npz in the
companions' own layout, so the report is built as `iapf report` builds it. Forces are not on
the bus: they are NaN in the data file.
"""

from __future__ import annotations

import asyncio
import signal
import sys
import time
from pathlib import Path

import aiomqtt
import numpy as np
from rich.console import Console
from rich.live import Live

from companion.fly.log import SAMPLE_FIELDS_1, SAMPLE_FIELDS_3
from companion.fly.supervisor import Progress, command_keys
from companion.mission import Mission
from companion.security.config import BrokerOptions
from companion.security.envelope import Signer
from companion.swarm.codec import StateMsg
from companion.swarm.topics import Topics
from companion.swarm.url import client_id


class BusRecorder:
    """Every vehicle's states as heard on the bus, in VehicleLog's samples.npz layout."""

    def __init__(self, ids: tuple[str, ...]) -> None:
        self.states: dict[str, list[StateMsg]] = {vid: [] for vid in ids}

    def add(self, st: StateMsg) -> None:
        rows = self.states.get(st.vehicle_id)
        if rows is not None and (not rows or st.t_s > rows[-1].t_s):
            rows.append(st)

    def arrays(self, vid: str) -> dict[str, np.ndarray]:
        rows = self.states[vid]
        n = len(rows)
        phases: list[str] = []
        for st in rows:
            if st.phase not in phases:
                phases.append(st.phase)
        out: dict[str, np.ndarray] = {k: np.full((n, 3), np.nan) for k in SAMPLE_FIELDS_3}
        out.update({k: np.full(n, np.nan) for k in SAMPLE_FIELDS_1})
        out["t_s"] = np.array([st.t_s for st in rows], dtype=float)
        out["q_m"] = np.array([st.q_m for st in rows], dtype=float).reshape(-1, 3)
        out["v_m_s"] = np.array([st.v_m_s for st in rows], dtype=float).reshape(-1, 3)
        out["u_m_s2"] = np.array(
            [st.a_m_s2 if st.a_m_s2 is not None else (np.nan,) * 3 for st in rows], dtype=float
        ).reshape(-1, 3)
        out["phase"] = np.array([phases.index(st.phase) for st in rows], dtype=np.int16)
        out["phase_names"] = np.asarray(phases, dtype=str)
        out["escape_active"] = np.array([st.escape_active for st in rows], dtype=bool)
        return out

    def save(self, out_dir: Path) -> dict[str, Path]:
        """RUN/vehicles/<id>/samples.npz for every vehicle heard; each vehicle's folder."""
        dirs: dict[str, Path] = {}
        for vid in self.states:
            folder = out_dir / "vehicles" / vid
            folder.mkdir(parents=True, exist_ok=True)
            dirs[vid] = folder
            if self.states[vid]:
                np.savez_compressed(folder / "samples.npz", allow_pickle=False,
                                    vehicle_id=np.asarray(vid), **self.arrays(vid))  # fmt: skip
        return dirs


class Monitor:
    """Watch ``mission`` on ``broker_url`` until every vehicle's companion has exited (its
    retained status says "exited"), Ctrl-C, or ``timeout_s``; then write the report."""

    def __init__(
        self,
        mission: Mission,
        broker_url: str,
        out_dir: Path,
        timeout_s: float,
        *,
        broker_options: BrokerOptions | None = None,
        signer: Signer | None = None,
    ) -> None:
        self.mission = mission
        self.broker_url = broker_url
        self.broker = (broker_options or BrokerOptions()).parse(broker_url)
        self.signer = signer  # the operator's: signs the keys' commands
        self.out_dir = out_dir
        self.timeout_s = timeout_s
        self.progress = Progress(mission)
        self.progress.broker_url = broker_url
        self.recorder = BusRecorder(mission.vehicle_ids)
        self.console = Console(highlight=False)
        self.stop_reason = "every companion exited"

    def all_exited(self) -> bool:
        su = self.progress.statuses
        return all(
            vid in su and not su[vid].online and su[vid].detail.startswith("exited")
            for vid in self.mission.vehicle_ids
        )

    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()

        def on_signal() -> None:
            self.stop_reason = "interrupted"
            stop.set()

        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, on_signal)
        self.console.print(f"swarm broker: {self.broker_url} (mission {self.mission.name})")
        live = None
        if self.console.is_terminal:
            live = Live(self.progress.table(0.0), console=self.console, refresh_per_second=4)
            live.start()
        t0 = time.perf_counter()
        fd = sys.stdin.fileno() if live is not None and sys.stdin.isatty() else None
        try:
            async with asyncio.TaskGroup() as tg:
                watcher = tg.create_task(self._watch(live, t0, stop))
                keys = tg.create_task(command_keys(fd, self.broker, self.progress, self.signer))
                try:
                    async with asyncio.timeout(self.timeout_s):
                        await stop.wait()
                except TimeoutError:
                    self.stop_reason = f"timeout after {self.timeout_s:g} s"
                watcher.cancel()
                keys.cancel()
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)
            if live is not None:
                live.update(self.progress.table(time.perf_counter() - t0))
                live.stop()
        return self._report(time.perf_counter() - t0)

    async def _watch(self, live: Live | None, t0: float, stop: asyncio.Event) -> None:
        b = self.broker
        topics = Topics(self.mission.name)
        while True:
            try:
                async with aiomqtt.Client(
                    b.host, b.port, identifier=client_id("iapf-monitor", self.mission.name, "view"),
                    username=b.username, password=b.password, tls_context=b.tls_context(),
                ) as client:  # fmt: skip
                    await client.subscribe(topics.all_state, qos=0)
                    await client.subscribe(topics.all_status, qos=1)
                    last = 0.0
                    async for msg in client.messages:
                        payload = msg.payload if isinstance(msg.payload, bytes) else b""
                        change = self.progress.on_message(topics, str(msg.topic), payload)
                        parsed = topics.parse(str(msg.topic))
                        if parsed is not None and parsed[1] == "state":
                            st = self.progress.states.get(parsed[0])
                            if st is not None:
                                self.recorder.add(st)
                        now = time.perf_counter() - t0
                        if change is not None and live is None:
                            self.console.print(f"{now:7.1f} s  {change[0]}: {change[1]}")
                        if live is not None and now - last > 0.25:
                            last = now
                            live.update(self.progress.table(now))
                        if change is not None and self.all_exited():
                            stop.set()
            except aiomqtt.MqttError as exc:
                self.progress.note = f"broker {b}: {exc}; retrying"
                await asyncio.sleep(0.5)

    def _report(self, wall_s: float) -> int:
        from companion.cli.simulate import succeeded, summary_table
        from companion.fly.merge import merge_logs
        from companion.report.writer import write_report

        dirs = self.recorder.save(self.out_dir)
        traj = merge_logs(self.mission, dirs)
        interrupted = self.stop_reason == "interrupted"
        if traj is None:
            verdict = "[bold yellow]interrupted[/]" if interrupted else "[bold red]FAILED[/]"
            self.console.print(f"{verdict}: no go phase heard on the bus; {self.out_dir}/")
            return 130 if interrupted else 1
        outcomes = {
            vid: su.detail.removeprefix("exited: ")
            for vid, su in self.progress.statuses.items()
            if vid in self.mission.vehicle_ids
        }
        lead = self.mission.vehicle_ids[self.mission.leader_index]
        summary = write_report(
            self.out_dir,
            self.mission,
            traj,
            wall_time_s=wall_s,
            producer="iapf monitor",
            source="swarm bus (states at the companions' --state-rate)",
            broker=self.broker_url,
            companion_outcome=outcomes,
            stop_reason="interrupted" if interrupted else outcomes.get(lead) or self.stop_reason,
        )
        self.console.print(summary_table(summary))
        ok = succeeded(summary) and all(o == "success" for o in outcomes.values())
        verdict = "[bold green]success[/]" if ok else "[bold red]FAILED[/]"
        if interrupted:
            verdict = "[bold yellow]interrupted[/]"
        self.console.print(f"{verdict}; report in {self.out_dir}/", soft_wrap=True)
        return 130 if interrupted else (0 if ok else 1)
