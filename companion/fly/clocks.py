"""Neighbours' clock offsets, measured from their state messages (pure, no I/O).

Every state message is stamped with its sender's swarm clock (its autopilot's SYSTEM_TIME).
Two autopilots' clocks need not agree: ArduCopter SITL instances launched across a second
boundary are about 1 s apart. A receiver sees ``now - t_msg = offset + delay`` for each new
message. The delay is never negative, so the offset is near the fastest deliveries: the 10th
percentile over a window is the offset plus the shortest usual delay. Not the minimum: a
receiver whose own telemetry is late for a moment sees messages "from the future", and one
such moment must not become an offset. Not the median: a broker that delivers seconds late for
part of the window would make that delay an offset, the neighbour's states would be taken as
fresh, and nothing would extrapolate them over the delay.

One direction alone cannot tell an offset from a delay: ``now - t_msg`` is the same for a clock
0.4 s behind and for a broker 0.4 s late. Both directions can, as NTP does. Every status carries
what its sender measures of the vehicles it hears (``StatusMsg.clocks``) and its own link's
one-way delay; so for a neighbour j that hears us, with m_ij ours of it and m_ji its of us,

    m_ij = (C_i - C_j) + (L_j - L_i) + d_ij        m_ji = (C_j - C_i) + (L_i - L_j) + d_ji

(C a clock, L a link's telemetry delay: each vehicle's "now" is its newest telemetry, d the
shortest usual bus delay), and with the bus alike both ways the clock difference is
``(m_ij - m_ji) / 2 - (L_j - L_i)``, whatever its size. ArduCopter SITL instances launched in
the same second are up to a second apart, by any fraction; emulators that slip under load drift
apart smoothly. Without the reverse measurement (a neighbour that does not hear us, or before
its first status) an offset beyond ``resolvable_s`` is taken out and one below it is taken as
delay (the raw age stays, as when clocks agree), with hysteresis: once taken out it stays out
until it falls below half of that, so an offset near the threshold does not move the
neighbour's extrapolation by the whole offset back and forth (three emulators 0.43-0.55 s apart
on a loaded machine came within 1.2 m of each other that way).

A state stamped too far ahead is refused (``future_limit``), but a measured *delay* never
tightens that bound: only a neighbour whose clock is measured ahead of ours (a negative
offset) widens it. Under load the bus can deliver seconds late for a while; taken as an offset,
that delay would have put the first fresh states after it "in the future" and refused them
(a follower on PX4 SITL with ``--link mavsdk`` on a busy machine dropped its whole formation's
states for about 10 s after the broker caught up, and braked, leaderless).

Whether a neighbour is alive is never decided on its timestamps: ``receipt_age`` is the time,
on our own clock, since its newest message was first seen, so a live neighbour is never
dropped as stale because its clock differs (nor kept because its clock runs ahead).
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass, field


@dataclass
class _Track:
    seq: int = -1
    seen_s: float = -float("inf")  # our clock when the newest message was first seen
    samples: deque[tuple[float, float]] = field(default_factory=deque)  # (now, now - t_msg)
    ordered: list[float] = field(default_factory=list)  # the samples' now - t_msg, sorted
    offset_s: float = 0.0
    # what the neighbour measures of us (its offset of our stamps) and its link's delay, from
    # its newest status; None before one said
    reverse_s: float | None = None
    their_delay_s: float = 0.0
    taken_out: bool = False  # |correction| beyond resolvable_s (hysteresis: module docstring)


def quantile_sorted(ordered: list[float], q: float) -> float:
    """``numpy.quantile(ordered, q)`` (its default, linear method, the same float operations)
    of a sorted, non-empty list: O(1) instead of a copy and a partition per message."""
    n = len(ordered)
    virtual = (n - 1) * q
    lo = math.floor(virtual)
    hi = min(lo + 1, n - 1)
    gamma = virtual - lo
    a, b = ordered[lo], ordered[hi]
    diff = b - a
    return b - diff * (1 - gamma) if gamma >= 0.5 else a + diff * gamma


@dataclass
class ClockOffsets:
    """``observe`` each neighbour's newest message once per tick; ``age`` and ``offset``."""

    window_s: float = 10.0
    resolvable_s: float = 0.5
    quantile: float = 0.1  # of now - t_msg over the window (module docstring)
    own_delay_s: float = 0.0  # how old our telemetry is (half TIMESYNC's delay), set by the owner
    _tracks: dict[str, _Track] = field(default_factory=dict)

    def observe(
        self, vehicle_id: str, seq: int, t_msg_s: float, now_s: float, *, offset: bool = True
    ) -> bool:
        """Record a message (its receipt always; with ``offset`` also an offset sample, which
        needs both clocks on the same time scale); True when this neighbour's offset crossed
        ``resolvable_s`` (either way), so the caller can say so."""
        tr = self._tracks.setdefault(vehicle_id, _Track())
        if seq == tr.seq:
            return False
        tr.seq = seq
        tr.seen_s = now_s
        if not offset:
            return False
        return self.observe_offset(vehicle_id, t_msg_s, now_s)

    def observe_offset(self, vehicle_id: str, t_msg_s: float, now_s: float) -> bool:
        """An offset sample only (no receipt): every authentic message, also one that is then
        refused as stamped too far ahead, so a neighbour whose clock runs seconds ahead is
        learnt instead of refused for ever. True as ``observe``."""
        tr = self._tracks.setdefault(vehicle_id, _Track())
        delay = now_s - t_msg_s
        tr.samples.append((now_s, delay))
        bisect.insort(tr.ordered, delay)
        while tr.samples and tr.samples[0][0] < now_s - self.window_s:
            _, old = tr.samples.popleft()
            del tr.ordered[bisect.bisect_left(tr.ordered, old)]
        tr.offset_s = quantile_sorted(tr.ordered, self.quantile)
        return self._note(tr)

    def observe_reverse(self, vehicle_id: str, their_offset_s: float, their_delay_s: float) -> bool:
        """What this neighbour measures of our stamps and its link's delay (its status); True
        as ``observe``."""
        tr = self._tracks.setdefault(vehicle_id, _Track())
        tr.reverse_s, tr.their_delay_s = their_offset_s, their_delay_s
        return self._note(tr)

    def _note(self, tr: _Track) -> bool:
        """Update whether the offset is taken out (hysteresis); True when that changed."""
        if not tr.samples:
            return False  # nothing measured this way yet: nothing to take out
        was = tr.taken_out
        size = abs(self._two_way(tr)) if tr.reverse_s is not None else abs(tr.offset_s)
        tr.taken_out = size > (0.5 * self.resolvable_s if was else self.resolvable_s)
        return was != tr.taken_out

    def _two_way(self, tr: _Track) -> float:
        assert tr.reverse_s is not None
        return 0.5 * (tr.offset_s - tr.reverse_s) - (tr.their_delay_s - self.own_delay_s)

    def offset(self, vehicle_id: str) -> float:
        """Measured offset (our clock minus theirs, plus the shortest usual delay) [s]; 0 when
        unknown."""
        tr = self._tracks.get(vehicle_id)
        return 0.0 if tr is None else tr.offset_s

    def future_limit(self, vehicle_id: str, now_s: float, slack_s: float) -> float:
        """The latest stamp a state of this neighbour may carry at ``now_s`` (our clock): ours
        plus ``slack_s``, plus how far its clock is measured ahead of ours. A neighbour whose
        states come late (behind, or delayed) gets no tighter bound than one on time."""
        return now_s + max(0.0, -self.offset(vehicle_id)) + slack_s

    def correction(self, vehicle_id: str) -> float:
        """What to add to this neighbour's timestamps to put them on our clock [s]: the two-way
        clock difference when it measures us, else the one-way offset when it is taken out."""
        tr = self._tracks.get(vehicle_id)
        if tr is None or not tr.samples:
            return 0.0
        if tr.reverse_s is not None:
            return self._two_way(tr)
        return tr.offset_s if tr.taken_out else 0.0

    def receipt_age(self, vehicle_id: str, now_s: float) -> float:
        """Our time since this neighbour's newest message was first seen [s] (inf: never)."""
        tr = self._tracks.get(vehicle_id)
        return float("inf") if tr is None else now_s - tr.seen_s

    def offsets(self) -> dict[str, float]:
        """Each measured neighbour's offset (one with offset samples only: a receipt alone,
        before our clock is on UNIX time, measures nothing, and a status must not say it does)."""
        return {vid: tr.offset_s for vid, tr in self._tracks.items() if tr.samples}
