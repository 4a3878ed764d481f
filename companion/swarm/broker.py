"""The embedded swarm broker (amqtt on loopback) for `iapf run`; `python -m companion.swarm.broker`."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import signal
import sys
from collections.abc import AsyncIterator
from typing import Any

BROKER_LOGGERS = ("amqtt", "transitions")


def broker_config(port: int) -> dict[str, Any]:
    return {
        "listeners": {"default": {"type": "tcp", "bind": f"127.0.0.1:{port}"}},
        "plugins": {
            "amqtt.plugins.authentication.AnonymousAuthPlugin": {"allow_anonymous": True},
        },
    }


@contextlib.asynccontextmanager
async def embedded_broker(port: int) -> AsyncIterator[None]:
    """An amqtt broker listening on 127.0.0.1:``port`` for the lifetime of the block."""
    from amqtt.broker import Broker

    for name in BROKER_LOGGERS:
        logging.getLogger(name).setLevel(logging.ERROR)
    broker = Broker(broker_config(port))
    await broker.start()
    try:
        yield
    finally:
        await broker.shutdown()


async def _serve(port: int) -> None:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    from companion.fly.parent import watch_parent

    watch_parent(stop.set)  # a broker of `iapf run` ends with it
    async with embedded_broker(port):
        print(f"broker mqtt://127.0.0.1:{port}", flush=True)
        print("READY", flush=True)
        await stop.wait()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m companion.swarm.broker")
    ap.add_argument("--port", type=int, required=True)
    args = ap.parse_args(argv)
    try:
        asyncio.run(_serve(args.port))
    except OSError as exc:
        print(f"broker: cannot listen on 127.0.0.1:{args.port} ({exc.strerror})", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
