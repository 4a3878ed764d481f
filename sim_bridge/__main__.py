"""`python -m sim_bridge`: run the emulator until SIGINT/SIGTERM (bad options: one line, exit 2)."""

from __future__ import annotations

import asyncio
import logging
import os
import signal
import sys
from collections.abc import Callable
from typing import NoReturn

from .config import Config, from_args, parser
from .errors import ConfigError
from .server import Emulator


class _OneLineParser:
    """argparse, but a usage error is one line on stderr and exit status 2."""

    def __init__(self) -> None:
        self.p = parser()
        self.p.error = self._error  # type: ignore[method-assign]

    def _error(self, message: str) -> NoReturn:
        print(f"{self.p.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


#: set by `iapf run` (its pid): the emulator ends when that process is no longer its parent
PARENT_PID_ENV = "IAPF_PARENT_PID"


def _watch_parent(on_gone: Callable[[], None], period_s: float = 0.5) -> None:
    """Fallback of the kernel's parent-death signal: poll our parent, call ``on_gone`` once
    it is not the one named in ``IAPF_PARENT_PID`` (it died and we were re-parented)."""
    text = os.environ.get(PARENT_PID_ENV, "")
    if not text.isdigit():
        return
    parent, loop = int(text), asyncio.get_running_loop()

    def check() -> None:
        if os.getppid() != parent:
            on_gone()
        else:
            loop.call_later(period_s, check)

    check()


async def _serve(cfg: Config) -> None:
    loop = asyncio.get_running_loop()
    async with Emulator(cfg) as emu:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, emu.close)
        _watch_parent(emu.close)
        for i, vid in enumerate(cfg.ids):
            print(
                f"vehicle {vid}: sysid {i + 1} compid 1 autopilot {cfg.autopilot} "
                f"sends to 127.0.0.1:{cfg.base_port + i} from 127.0.0.1:{emu.local_port(i)}"
                + (f" (+ gcs 127.0.0.1:{cfg.gcs_port})" if cfg.gcs_port is not None else "")
                + (f" tcp 127.0.0.1:{emu.tcp_port(i)}" if cfg.tcp_base_port is not None else ""),
                flush=True,
            )
        print("READY", flush=True)
        await emu.wait_closed()


def main(argv: list[str] | None = None) -> int:
    ns = _OneLineParser().p.parse_args(argv)
    try:
        cfg = from_args(ns)
    except ConfigError as exc:
        print(f"sim_bridge: {exc}", file=sys.stderr)
        return 2
    logging.basicConfig(
        level=getattr(logging, ns.log_level.upper()),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        asyncio.run(_serve(cfg))
    except OSError as exc:
        print(f"sim_bridge: cannot open sockets on 127.0.0.1 ({exc.strerror})", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
