"""The one simulated clock: simulated seconds run ``speedup`` times faster than the wall clock."""

from __future__ import annotations

from collections.abc import Callable


class SimClock:
    """Maps a monotonic wall clock onto simulated time.

    ``target_s()`` is where simulated time should be now; the server steps the physics up to it in
    fixed steps, so the state only ever changes at multiples of the physics step. When the process
    cannot keep up, ``slip()`` lets simulated time fall back instead of bursting to catch up.
    """

    def __init__(self, speedup: float, wall: Callable[[], float]) -> None:
        if not speedup > 0:
            raise ValueError(f"speedup must be > 0 (got {speedup})")
        self.speedup = speedup
        self._wall = wall
        self._wall0 = wall()
        self._sim0 = 0.0
        self.slipped_s = 0.0

    def target_s(self) -> float:
        """Simulated time the run should have reached now [s]."""
        return self._sim0 + (self._wall() - self._wall0) * self.speedup

    def wall_delay_s(self, sim_time_s: float) -> float:
        """Wall seconds until simulated time ``sim_time_s`` (<= 0 if already past)."""
        return (sim_time_s - self.target_s()) / self.speedup

    def anchor(self, sim_s: float) -> None:
        """Declare that simulated time is ``sim_s`` now (start of the run)."""
        self._wall0 = self._wall()
        self._sim0 = sim_s

    def slip(self, reached_s: float) -> None:
        """Re-anchor the clock at ``reached_s`` now (we fell behind); the lag is accumulated."""
        self.slipped_s += max(0.0, self.target_s() - reached_s)
        self._wall0 = self._wall()
        self._sim0 = reached_s
