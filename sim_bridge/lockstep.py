"""Lockstep bookkeeping (pure): how far simulated time may run, given who answered which step.

The emulator runs in lockstep with its controllers the way PX4 SITL runs with its simulator:

- Every LOCAL_POSITION_NED the emulator sends to a *member* is a question, "step at
  ``time_boot_ms`` = t: what do you do?" (``asked``).
- A member answers with a TIMESYNC request (``tc1 = 0``) whose ``ts1`` is that same t in
  nanoseconds: in lockstep the companion's clock *is* the vehicle's simulated time, so it stamps
  its answer with the step it answers (``answered``). A setpoint it sends for the step goes out
  before the TIMESYNC, so it is in when the answer is.
- Simulated time may pass t (plus the largest one-way emulated latency, so the question can be
  delivered at all) only once every member has answered t (``horizon_s``). Every question is
  kept until answered (``pending``): with a latency longer than the telemetry period, several
  are on their way at once, and the horizon is the *oldest* one's. (It was the newest's, which
  each new question pushed ahead before time reached it: with 150 ms of latency lockstep never
  held time, the emulator ran free at `--speedup max` and its companions fell seconds behind.)
  An answer to t answers every question before t too: a companion that reads only the newest
  position answers only that.
- A vehicle becomes a member with its first answer stamped near the current simulated time;
  plain MAVLink clients (QGroundControl, MAVSDK, pymavlink scripts) never send such a TIMESYNC
  and the emulator never waits for them. A member that has not answered within the emulator's
  wall-clock bound is dropped (``give_up``) and counted; its next answer makes it a member again.

No sockets, no clocks: times are parameters, so the rules are unit-testable.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

#: An answer stamped further than this from the simulated time is not a lockstep answer [ms]
#: (a client stamping TIMESYNC with its own clock, e.g. MAVSDK's, almost never lands in it).
JOIN_WINDOW_MS = 1000
#: Stamps and questions are whole milliseconds; an answer this far below the question counts.
STAMP_TOLERANCE_MS = 1
#: A TIMESYNC request (tc1 = 0) with this ``ts1`` is a member saying goodbye (a companion that
#: ends): it stops being waited for at once instead of after the wall-clock bound. Any
#: autopilot just answers it as the TIMESYNC it is.
LEAVE_TS1 = -1


@dataclass
class Lockstep:
    """Members, their open questions and answers, and the counters the emulator reports."""

    n: int
    #: largest emulated one-way latency (latency + jitter, plus two physics steps) [s]: a question
    #: needs it to arrive
    hold_s: float = 0.0
    member: np.ndarray = field(init=False)
    asked_ms: np.ndarray = field(init=False)
    answered_ms: np.ndarray = field(init=False)
    #: per vehicle: members dropped after the wall-clock bound passed without an answer
    timeouts: np.ndarray = field(init=False)
    #: per vehicle: answers received
    answers: np.ndarray = field(init=False)
    #: members that said goodbye (``left``)
    leaves: int = 0
    #: how often simulated time had to wait for an answer, and for how long in all [wall s]
    waits: int = 0
    wait_wall_s: float = 0.0
    #: answers of a member stamped before the join window (a member running late): counted
    late_answers: int = 0
    _horizon: float | None = field(default=None, init=False)
    #: per vehicle: the questions (time_boot_ms) not answered yet, oldest first
    pending: list[deque[int]] = field(init=False)

    def __post_init__(self) -> None:
        self.member = np.zeros(self.n, dtype=bool)
        self.asked_ms = np.full(self.n, -1, dtype=np.int64)
        self.answered_ms = np.full(self.n, -1, dtype=np.int64)
        self.timeouts = np.zeros(self.n, dtype=np.int64)
        self.answers = np.zeros(self.n, dtype=np.int64)
        self.pending = [deque() for _ in range(self.n)]

    @property
    def any_member(self) -> bool:
        return bool(self.member.any())

    def asked(self, i: int, t_ms: int) -> None:
        """Vehicle ``i`` was sent its position at ``t_ms``: a member must answer it."""
        if self.member[i] and t_ms > self.asked_ms[i]:
            self.asked_ms[i] = t_ms
            self.pending[i].append(t_ms)
            self._horizon = None

    def answered(self, i: int, stamp_ms: int, now_ms: int) -> bool:
        """A TIMESYNC request stamped ``stamp_ms`` came from vehicle ``i``'s peer at simulated
        ``now_ms``; True when it is a lockstep answer (it joins ``i`` when not a member)."""
        if stamp_ms > now_ms + STAMP_TOLERANCE_MS:
            return False
        if stamp_ms < now_ms - JOIN_WINDOW_MS:
            # too old to join with; from a member, a late answer still answers its questions
            if not self.member[i] or stamp_ms < self.answered_ms[i]:
                return False
            self.late_answers += 1
        self.answers[i] += 1
        if not self.member[i]:
            self.member[i] = True
            self.asked_ms[i] = stamp_ms
            self.pending[i].clear()
        self.answered_ms[i] = max(int(self.answered_ms[i]), stamp_ms)
        q, upto = self.pending[i], int(self.answered_ms[i]) + STAMP_TOLERANCE_MS
        while q and q[0] <= upto:
            q.popleft()
        self._horizon = None
        return True

    def _oldest_open_ms(self) -> np.ndarray:
        """Per vehicle, its oldest unanswered question [ms]; -1 where none is open."""
        return np.array(
            [q[0] if q and m else -1 for q, m in zip(self.pending, self.member, strict=True)],
            dtype=np.int64,
        )

    def horizon_s(self) -> float:
        """Simulated time may be stepped up to here [s] (inf: no open question)."""
        if self._horizon is None:
            oldest = self._oldest_open_ms()
            open_ = oldest >= 0
            if open_.any():
                self._horizon = float(oldest[open_].min()) / 1000.0 + self.hold_s
            else:
                self._horizon = math.inf
        return self._horizon

    def blocking(self, next_step_s: float) -> list[int]:
        """Members whose open question stops a step that would end at ``next_step_s``."""
        if self.horizon_s() >= next_step_s - 1e-9:
            return []
        limit = next_step_s - self.hold_s
        oldest = self._oldest_open_ms()
        rows = np.flatnonzero((oldest >= 0) & (oldest / 1000.0 < limit - 1e-9))
        return [int(i) for i in rows]

    def left(self, i: int) -> None:
        """Vehicle ``i``'s member said goodbye: stop waiting for it (its next answer joins it
        again)."""
        if self.member[i]:
            self.member[i] = False
            self.pending[i].clear()
            self.leaves += 1
            self._horizon = None

    def give_up(self, vehicles: list[int]) -> None:
        """The wall-clock bound passed: drop these members (counted) and step on."""
        for i in vehicles:
            self.member[i] = False
            self.pending[i].clear()
            self.timeouts[i] += 1
        self._horizon = None

    def summary(self) -> dict[str, object]:
        return {
            "members": int(self.member.sum()),
            "answers": int(self.answers.sum()),
            "waits": self.waits,
            "wait_wall_s": round(self.wait_wall_s, 3),
            "timeouts": [int(x) for x in self.timeouts],
            "timeouts_total": int(self.timeouts.sum()),
            "leaves": self.leaves,
            "late_answers": self.late_answers,
        }
