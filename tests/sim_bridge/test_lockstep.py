"""Lockstep: simulated time waits for the controllers that answer each step, and only for them.

Unit tests of the pure bookkeeping (``sim_bridge.lockstep``), then the real emulator process
with real pymavlink peers on loopback: a slow controller is never outrun (every position it is
sent is exactly one step after the previous one, whatever the machine's load), a silent member
is dropped after the bound and counted, and a client that never answers is never waited for.
"""

from __future__ import annotations

import asyncio
import json
import math
import statistics
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from sim_bridge.lockstep import Lockstep
from tests.sim_bridge.conftest import run_emulator
from tests.support import wait_until

PERIOD_MS = 40  # the peers ask for LOCAL_POSITION_NED at 25 Hz


# -- the bookkeeping ---------------------------------------------------------------------------


def test_a_question_holds_time_until_it_is_answered() -> None:
    ls = Lockstep(2)
    assert ls.horizon_s() == math.inf
    ls.asked(0, 1000)  # not a member yet: no question
    assert ls.horizon_s() == math.inf
    assert ls.answered(0, 1000, now_ms=1000)
    ls.asked(0, 1040)
    assert ls.horizon_s() == 1.04
    assert ls.blocking(1.044) == [0]
    assert ls.blocking(1.04) == []  # stepping *to* the question is allowed
    assert ls.answered(0, 1040, now_ms=1040)
    assert ls.horizon_s() == math.inf
    assert ls.blocking(1.044) == []


def test_latency_lets_time_run_until_the_question_can_arrive() -> None:
    ls = Lockstep(1, hold_s=0.15)
    ls.answered(0, 0, now_ms=0)
    ls.asked(0, 40)
    assert math.isclose(ls.horizon_s(), 0.19)
    assert ls.blocking(0.18) == []
    assert ls.blocking(0.194) == [0]


def test_questions_in_flight_hold_time_from_the_oldest() -> None:
    # 200 ms of latency, a question every 40 ms: five are on their way at once, and time may
    # run only to the oldest unanswered one plus the latency (each new one must not push the
    # horizon ahead of time: it did, and lockstep never held)
    ls = Lockstep(1, hold_s=0.2)
    assert ls.answered(0, 0, now_ms=0)
    t_ms, held_at = 0, None
    while t_ms < 5000 and held_at is None:
        if t_ms % 40 == 0 and t_ms > 0:
            ls.asked(0, t_ms)
        if ls.blocking((t_ms + 4) / 1000.0):
            held_at = t_ms
        t_ms += 4
    assert held_at == 240, held_at
    # an answer to an older question moves the horizon to the next one; the newest, to none
    assert ls.answered(0, 40, now_ms=240)
    assert math.isclose(ls.horizon_s(), 0.28)
    assert ls.answered(0, 240, now_ms=240)
    assert ls.horizon_s() == math.inf


def test_a_member_running_late_still_answers() -> None:
    # a member whose answers come in more than the join window late still answers its
    # questions (counted), instead of being neither waited for nor dropped
    ls = Lockstep(1, hold_s=0.0)
    ls.answered(0, 0, now_ms=0)
    ls.asked(0, 40)
    assert ls.answered(0, 40, now_ms=40 + 1500)
    assert ls.horizon_s() == math.inf and ls.summary()["late_answers"] == 1
    assert not ls.answered(0, 20, now_ms=3000), "older than its newest answer: not an answer"


def test_answers_not_on_simulated_time_are_not_lockstep() -> None:
    ls = Lockstep(1)
    # a client stamping TIMESYNC with its own (e.g. steady) clock
    assert not ls.answered(0, 10_000_000, now_ms=5000)
    assert not ls.answered(0, 1000, now_ms=5000)  # more than JOIN_WINDOW_MS in the past
    assert not ls.member[0]
    ls.asked(0, 5040)
    assert ls.horizon_s() == math.inf


def test_a_member_that_says_goodbye_is_not_waited_for() -> None:
    ls = Lockstep(2)
    ls.answered(0, 0, now_ms=0)
    ls.answered(1, 0, now_ms=0)
    ls.asked(0, 40)
    ls.asked(1, 40)
    ls.answered(0, 40, now_ms=40)
    assert ls.blocking(0.044) == [1]
    ls.left(1)  # its companion ended: no wall-clock wait, no timeout
    assert ls.blocking(0.044) == []
    summary = ls.summary()
    assert summary["timeouts"] == [0, 0] and summary["leaves"] == 1
    ls.left(1)  # said twice: counted once
    assert ls.summary()["leaves"] == 1


def test_a_silent_member_is_dropped_counted_and_can_come_back() -> None:
    ls = Lockstep(2)
    ls.answered(0, 0, now_ms=0)
    ls.answered(1, 0, now_ms=0)
    ls.asked(0, 40)
    ls.asked(1, 40)
    ls.answered(0, 40, now_ms=40)
    assert ls.blocking(0.044) == [1]
    ls.give_up([1])
    assert ls.blocking(0.044) == []
    assert ls.summary()["timeouts"] == [0, 1]
    assert ls.answered(1, 80, now_ms=80)
    ls.asked(1, 120)
    assert ls.blocking(0.124) == [1]


# -- the real emulator -------------------------------------------------------------------------


class Peer(asyncio.DatagramProtocol):
    """A controller on vehicle ``sysid``'s port: records every LOCAL_POSITION_NED time and,
    while ``answering``, answers each one after ``delay_s`` of wall time (a slow machine)."""

    def __init__(self, sysid: int, *, answering: bool, delay_s: float = 0.0) -> None:
        self.sysid = sysid
        self.answering = answering
        self.delay_s = delay_s
        self.mav = mavlink.MAVLink(None, srcSystem=240 + sysid, srcComponent=191)
        self.mav.robust_parsing = True
        self.transport: Any = None
        self.emulator: Any = None
        self.times_ms: list[int] = []
        self.lag_ms: list[float] = []  # emulator's time when our answer came in - its stamp
        self.answered_ms: list[float] = []  # the stamp of each of those answers
        self._answering: set[asyncio.TimerHandle] = set()

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport

    def _send(self, msg: Any) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.sendto(msg.pack(self.mav), self.emulator)

    def datagram_received(self, data: bytes, addr: Any) -> None:
        if self.emulator is None:
            self.emulator = addr
            self._send(
                self.mav.command_long_encode(
                    self.sysid, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, PERIOD_MS * 1000, 0, 0, 0, 0, 0,
                )
            )  # fmt: skip
        for msg in self.mav.parse_buffer(data) or []:
            if msg.get_type() == "TIMESYNC" and msg.tc1 != 0:
                self.lag_ms.append((msg.tc1 - msg.ts1) / 1e6)
                self.answered_ms.append(msg.ts1 / 1e6)
            if msg.get_type() != "LOCAL_POSITION_NED":
                continue
            self.times_ms.append(msg.time_boot_ms)
            if self.answering:
                t = msg.time_boot_ms
                loop = asyncio.get_running_loop()
                loop.call_later(self.delay_s, self._answer, t)

    def _answer(self, t_ms: int) -> None:
        if self.answering:
            self._send(self.mav.timesync_encode(0, t_ms * 1_000_000))


async def _peers(base: int, specs: list[dict[str, Any]]) -> list[Peer]:
    loop = asyncio.get_running_loop()
    peers = []
    for i, spec in enumerate(specs):
        _, peer = await loop.create_datagram_endpoint(
            lambda i=i, spec=spec: Peer(i + 1, **spec), local_addr=("127.0.0.1", base + i)
        )
        peers.append(peer)
    return peers


def _steps_after(times: list[int], t0_ms: int) -> list[int]:
    later = [t for t in times if t >= t0_ms]
    return [b - a for a, b in zip(later, later[1:], strict=False)]


async def test_a_slow_controller_is_never_outrun(tmp_path: Path) -> None:
    """At --speedup max a member that takes 30 wall ms per answer (slower than the 40 ms
    period at any speed-up above 1.3) is never outrun: when its answer to the position at t
    comes in, the emulator is still at t (its TIMESYNC reply, tc1, says so), and positions
    come exactly one period apart. A plain client on the other vehicle that never answers is
    never waited for."""
    stats = tmp_path / "stats.json"
    args = ("--lockstep", "--speedup", "max", "--boot-s", "0", "--stats-out", str(stats))
    async with run_emulator(*args, vehicles=2) as emu:
        slow, plain = await _peers(
            emu.base_port, [{"answering": True, "delay_s": 0.03}, {"answering": False}]
        )
        await wait_until(lambda: len(slow.lag_ms) >= 60, timeout_s=60.0)
        n = len(slow.times_ms)
        slow.transport.close()
        plain.transport.close()
    assert n >= 60
    # the answers to positions sent before its first answer made it a member come in late
    # (until then the emulator runs free at 20x, stepping on wall-clock ticks); from the step
    # it joined on, every answer finds simulated time exactly at the step it answers, and
    # positions come exactly one period apart
    joined = next(k for k, lag in enumerate(slow.lag_ms) if lag < 1.0)
    steps = _steps_after(slow.times_ms, round(slow.answered_ms[joined]))
    assert steps and set(steps) == {PERIOD_MS}, f"steps between positions: {sorted(set(steps))}"
    in_step = slow.lag_ms[joined:]
    assert len(in_step) >= 40
    assert max(in_step) < 1.0, f"simulated time ran ahead by up to {max(in_step)} ms"
    summary = json.loads(stats.read_text())
    lock = summary["lockstep"]
    assert lock["timeouts"][1] == 0  # the plain client is never a member
    assert lock["answers"] >= n - 1
    assert lock["waits"] > 0


async def test_with_latency_a_slow_controller_is_still_waited_for(tmp_path: Path) -> None:
    """150 ms + 50 ms of emulated latency each way at --speedup max: a member answering after
    30 wall ms is waited for (it was not: each new question moved the horizon ahead, the
    emulator ran free and the answers fell seconds behind). Its answers reach the emulator
    at most a round trip of emulated latency after the step they answer."""
    stats = tmp_path / "stats.json"
    args = ("--lockstep", "--speedup", "max", "--boot-s", "0", "--stats-out", str(stats),
            "--latency-ms", "150", "--jitter-ms", "50")  # fmt: skip
    async with run_emulator(*args, vehicles=1) as emu:
        (slow,) = await _peers(emu.base_port, [{"answering": True, "delay_s": 0.03}])
        await wait_until(lambda: len(slow.lag_ms) >= 100, timeout_s=90.0)
        slow.transport.close()
    # the answers to questions sent before its first answer made it a member, and still on
    # their way then, come in late: from one second after it joined, each is in step
    t_join = slow.answered_ms[0]
    in_step = [lag for lag, t in zip(slow.lag_ms, slow.answered_ms, strict=True)
               if t >= t_join + 1000.0]  # fmt: skip
    assert len(in_step) >= 40
    # tc1 - ts1: the question's way out (<= 208 ms with the grid margin) and the answer's
    # way in (<= 200 ms) of simulated time, whatever the machine's load
    assert max(in_step) <= 420.0, f"simulated time ran ahead by up to {max(in_step)} ms"
    lock = json.loads(stats.read_text())["lockstep"]
    assert lock["waits"] > 0 and lock["timeouts_total"] == 0


async def test_without_lockstep_the_same_controller_is_outrun() -> None:
    """The contrast: free-running at a speed-up of 20, the same 30 ms answer comes in when
    simulated time is well past the step it answers."""
    async with run_emulator("--speedup", "20", "--boot-s", "0", vehicles=1) as emu:
        (slow,) = await _peers(emu.base_port, [{"answering": True, "delay_s": 0.03}])
        await wait_until(lambda: len(slow.lag_ms) >= 10, timeout_s=60.0)
        slow.transport.close()
    # more than one physics step (the median: a machine too busy to run at 20x, or a stalled
    # emulator, lets some answers in on time; without lockstep nothing makes them wait)
    assert statistics.median(slow.lag_ms) > 4.0


async def test_a_member_that_goes_silent_is_dropped_and_counted(tmp_path: Path) -> None:
    stats = tmp_path / "stats.json"
    args = (
        "--lockstep", "--speedup", "max", "--boot-s", "0", "--lockstep-wait-s", "0.3",
        "--stats-out", str(stats),
    )  # fmt: skip
    async with run_emulator(*args, vehicles=1) as emu:
        (peer,) = await _peers(emu.base_port, [{"answering": True}])
        await wait_until(lambda: len(peer.times_ms) >= 20, timeout_s=60.0)
        peer.answering = False
        stopped_at = peer.times_ms[-1]
        # time goes on without it (after the bound), free of lockstep
        await wait_until(lambda: peer.times_ms[-1] > stopped_at + 20 * PERIOD_MS, timeout_s=60.0)
        peer.transport.close()
    lock = json.loads(stats.read_text())["lockstep"]
    assert lock["timeouts"] == [1]
    assert lock["members"] == 0
