"""The parameter journal's restore never fails the exit it runs in (a pure unit test)."""

from __future__ import annotations

from typing import Any, cast

from companion.errors import LinkLost
from companion.mavlink.param_journal import ParamJournal


class DeadLink:
    """Stands in for a VehicleLink whose transport has closed: every call raises LinkLost."""

    async def set_param(self, name: str, value: float) -> None:
        raise LinkLost("tcpout://127.0.0.1:5760 closed the connection")

    async def get_param(self, name: str) -> float:
        raise LinkLost("tcpout://127.0.0.1:5760 closed the connection")


async def test_a_lost_link_fails_the_restore_not_the_exit() -> None:
    events: list[tuple[str, dict[str, Any]]] = []
    journal = ParamJournal("L", on_event=lambda t, name, **f: events.append((name, f)))
    journal.original = {"FENCE_ENABLE": 0.0, "FENCE_RADIUS": 300.0}
    link = cast(Any, DeadLink())
    out = await journal.restore(link)
    assert [r.ok for r in out] == [False, False]
    assert all("closed the connection" in (r.error or "") for r in out)
    assert [name for name, _ in events].count("param_restore_failed") == 2
    # and as the context manager the companion uses: its own error is the one that leaves
    try:
        async with journal.restoring(link):
            raise LinkLost("the companion's own error")
    except LinkLost as exc:
        assert "own error" in str(exc)
    else:
        raise AssertionError("the companion's error was swallowed")


async def test_an_undo_that_fails_is_an_event_and_the_parameters_are_still_restored() -> None:
    events: list[tuple[str, dict[str, Any]]] = []
    journal = ParamJournal("L", on_event=lambda t, name, **f: events.append((name, f)))
    journal.original = {"FENCE_TYPE": 3.0}
    order: list[str] = []

    async def clear(link: Any) -> None:
        order.append("clear")
        raise LinkLost("tcpout://127.0.0.1:5760 closed the connection")

    journal.undo("fence items", clear)
    out = await journal.restore(cast(Any, DeadLink()))
    assert order == ["clear"] and [r.name for r in out] == ["FENCE_TYPE"]
    failed = [f for name, f in events if name == "undo_failed"]
    assert failed == [{"what": "fence items",
                       "error": "tcpout://127.0.0.1:5760 closed the connection"}]  # fmt: skip
    assert await journal.restore(cast(Any, DeadLink())) and order == ["clear"], "undone once"
