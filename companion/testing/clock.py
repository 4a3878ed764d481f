"""A virtual clock for asyncio: an event loop whose time jumps to the next deadline (trio style).

``VirtualClock().run(main())`` runs ``main`` like ``asyncio.run`` on a loop whose ``time()``
is the clock's: it stands still while any task can run, and when every task waits, it jumps
straight to the earliest deadline (a sleep, an ``asyncio.timeout``, a ``call_later``) instead
of waiting for it. So a minute of flight takes the CPU time its computation takes, and a run
is deterministic: the same program reaches the same times in the same order, however loaded
the machine is. Real I/O still works (the selector is polled first); a loop with no deadline
left and nothing but real I/O to wait for waits for it at most ``deadlock_s`` wall seconds, then
raises ``Deadlock`` (every task waits for something that cannot come).
"""

from __future__ import annotations

import asyncio
import selectors
from collections.abc import Coroutine, Mapping
from typing import Any, TypeVar

T = TypeVar("T")


class Deadlock(RuntimeError):
    """Every task waits, no deadline is set and no I/O came."""


class VirtualClock:
    """Virtual seconds since ``start_s``; ``time()`` reads it, ``run`` flies a program on it."""

    def __init__(self, start_s: float = 0.0, *, deadlock_s: float = 5.0) -> None:
        self._now = start_s
        self.deadlock_s = deadlock_s
        self.jumps = 0  # how often every task waited and the clock jumped

    def time(self) -> float:
        return self._now

    def _jump(self, by_s: float) -> None:
        self._now += by_s
        self.jumps += 1

    def new_event_loop(self) -> asyncio.AbstractEventLoop:
        """An event loop on this clock (one at a time)."""
        return _VirtualLoop(self)

    def run(self, main: Coroutine[Any, Any, T]) -> T:
        """Run ``main`` to completion on a new event loop on this clock; its result."""
        with asyncio.Runner(loop_factory=self.new_event_loop) as runner:
            return runner.run(main)


class _JumpingSelector(selectors.BaseSelector):
    """The real selector, polled; where the loop would block until a deadline, the clock jumps."""

    def __init__(self, clock: VirtualClock) -> None:
        self._inner = selectors.DefaultSelector()
        self._clock = clock

    def register(self, fileobj: Any, events: int, data: Any = None) -> selectors.SelectorKey:
        return self._inner.register(fileobj, events, data)

    def unregister(self, fileobj: Any) -> selectors.SelectorKey:
        return self._inner.unregister(fileobj)

    def modify(self, fileobj: Any, events: int, data: Any = None) -> selectors.SelectorKey:
        return self._inner.modify(fileobj, events, data)

    def select(self, timeout: float | None = None) -> list[tuple[selectors.SelectorKey, int]]:
        ready = self._inner.select(0)
        if ready or (timeout is not None and timeout <= 0):
            return ready
        if timeout is None:
            ready = self._inner.select(self._clock.deadlock_s)
            if not ready:
                raise Deadlock(
                    f"every task waits, with no deadline, for something that did not come in "
                    f"{self._clock.deadlock_s:g} wall s"
                )
            return ready
        self._clock._jump(timeout)
        return []

    def close(self) -> None:
        self._inner.close()

    def get_key(self, fileobj: Any) -> selectors.SelectorKey:
        return self._inner.get_key(fileobj)

    def get_map(self) -> Mapping[Any, selectors.SelectorKey]:
        return self._inner.get_map()


class _VirtualLoop(asyncio.SelectorEventLoop):
    def __init__(self, clock: VirtualClock) -> None:
        self._virtual = clock
        super().__init__(_JumpingSelector(clock))

    def time(self) -> float:
        return self._virtual.time()
