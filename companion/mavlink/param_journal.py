"""Every autopilot parameter a companion changes, with its value before, restored at the end."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass

from companion.errors import CommandRejected, LinkLost, WaitTimeout
from companion.mavlink.api import VehicleLink

log = logging.getLogger(__name__)

EventSink = Callable[..., None]  # VehicleLog.event(t, name, **fields)


@dataclass(frozen=True, slots=True)
class Restored:
    """One parameter put back: what it was, what reading it back gave, or why it failed."""

    name: str
    original: float
    read_back: float | None
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.error is None


class ParamJournal:
    """``set`` (or ``remember`` before a command that sets one, e.g. PX4's takeoff and
    MIS_TAKEOFF_ALT) reads a parameter's value before the first change; ``restore`` writes
    every one back and reads it back. ``restoring(link)`` does that when its block ends,
    however it ends (normal exit, error, Ctrl-C / SIGTERM cancelling the companion).
    ``undo`` adds another change to take back first (e.g. the fence items it uploaded)."""

    def __init__(self, name: str = "vehicle", on_event: EventSink | None = None) -> None:
        self.name = name
        self.original: dict[str, float] = {}
        self._undo: dict[str, Callable[[VehicleLink], Awaitable[None]]] = {}
        self._on_event = on_event

    def undo(self, what: str, action: Callable[[VehicleLink], Awaitable[None]]) -> None:
        """At ``restore``, before the parameters, ``await action(link)`` (once; ``what``
        names it in the log and in the ``undone`` / ``undo_failed`` events)."""
        self._undo[what] = action

    async def remember(self, link: VehicleLink, param: str) -> None:
        """Read ``param`` once, before anything changes it (a failed read raises: a value
        that cannot be restored must not be changed)."""
        if param not in self.original:
            self.original[param] = await link.get_param(param)

    async def set(self, link: VehicleLink, param: str, value: float) -> None:
        await self.remember(link, param)
        await link.set_param(param, value)

    async def restore(self, link: VehicleLink, timeout_s: float = 15.0) -> list[Restored]:
        """Write every remembered value back and read it back; never raises (each failure
        is in the result, logged, and sent to ``on_event`` as ``param_restore_failed``)."""
        out: list[Restored] = []
        try:
            async with asyncio.timeout(timeout_s):
                while self._undo:
                    await self._undo_one(link, *self._undo.popitem())
                for param, value in self.original.items():
                    out.append(await self._restore_one(link, param, value))
        except TimeoutError:
            done = {r.name for r in out}
            out += [Restored(p, v, None, f"not restored within {timeout_s:g} s")
                    for p, v in self.original.items() if p not in done]  # fmt: skip
        for r in out:
            if not r.ok:
                log.error("%s: parameter %s not restored to %g: %s", self.name, r.name,
                          r.original, r.error)  # fmt: skip
                self._event("param_restore_failed", param=r.name, original=r.original,
                            read_back=r.read_back, error=r.error)  # fmt: skip
        if out:
            self._event("params_restored", params={r.name: r.original for r in out if r.ok},
                        failed=[r.name for r in out if not r.ok])  # fmt: skip
        return out

    async def _undo_one(
        self, link: VehicleLink, what: str, action: Callable[[VehicleLink], Awaitable[None]]
    ) -> None:
        try:
            await action(link)
        except (CommandRejected, WaitTimeout, LinkLost) as exc:
            log.error("%s: %s not undone: %s", self.name, what, exc)
            self._event("undo_failed", what=what, error=str(exc))
            return
        log.info("%s: %s undone", self.name, what)
        self._event("undone", what=what)

    async def _restore_one(self, link: VehicleLink, param: str, value: float) -> Restored:
        try:
            await link.set_param(param, value)
            got = await link.get_param(param)
        except (CommandRejected, WaitTimeout, LinkLost) as exc:
            # a lost link fails the restore, never the exit it runs in: the companion's own
            # error (LinkLost, the one its log and status name) stays the one it ends with
            return Restored(param, value, None, str(exc))
        if not math.isclose(got, value, rel_tol=1e-5, abs_tol=1e-6):
            return Restored(param, value, got, f"read back {got:g}")
        return Restored(param, value, got)

    @contextlib.asynccontextmanager
    async def restoring(self, link: VehicleLink) -> AsyncIterator[ParamJournal]:
        try:
            yield self
        finally:
            await self.restore(link)

    def _event(self, name: str, **fields: object) -> None:
        if self._on_event is not None:
            self._on_event(None, name, **fields)
