"""Children of `iapf run` end with it: a watch of the parent process (PDEATHSIG's fallback)."""

from __future__ import annotations

import asyncio
import logging
import os
from collections.abc import Callable

log = logging.getLogger(__name__)

#: `iapf run` puts its pid here in every child's environment (companion.fly.supervisor)
PARENT_PID_ENV = "IAPF_PARENT_PID"
WATCH_PERIOD_S = 0.5


def watch_parent(on_gone: Callable[[], object], period_s: float = WATCH_PERIOD_S) -> None:
    """Call ``on_gone`` (once, in the running loop) when the process named by
    ``IAPF_PARENT_PID`` is no longer our parent: it died, even by SIGKILL, and we were
    re-parented. The kernel's PR_SET_PDEATHSIG does the same on Linux; this covers the rest
    (and a parent that died before the child could ask for it). No-op without the variable."""
    text = os.environ.get(PARENT_PID_ENV)
    if not text or not text.isdigit():
        return
    parent = int(text)
    loop = asyncio.get_running_loop()

    def check() -> None:
        if os.getppid() != parent:
            log.warning("parent process %d is gone: stopping", parent)
            on_gone()
            return
        loop.call_later(period_s, check)

    check()
