"""The embedded swarm broker (amqtt on loopback) for `iapf run`; `python -m companion.swarm.broker`.

Anonymous and plain by default (loopback, for runs on one machine). With a password file
(``USER:HASH`` lines, argon2 hashes as amqtt's FileAuthPlugin reads them) anonymous clients are
refused; with a certificate and key the listener speaks TLS only (mqtts://).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import signal
import sys
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

BROKER_LOGGERS = ("amqtt", "transitions")


def broker_config(
    port: int,
    *,
    password_file: Path | None = None,
    certfile: Path | None = None,
    keyfile: Path | None = None,
) -> dict[str, Any]:
    listener: dict[str, Any] = {"type": "tcp", "bind": f"127.0.0.1:{port}"}
    if certfile is not None and keyfile is not None:
        listener.update(ssl=True, certfile=str(certfile), keyfile=str(keyfile))
    auth = "amqtt.plugins.authentication"
    plugins: dict[str, Any] = {
        f"{auth}.AnonymousAuthPlugin": {"allow_anonymous": password_file is None}
    }
    if password_file is not None:
        plugins[f"{auth}.FileAuthPlugin"] = {"password_file": str(password_file)}
    return {"listeners": {"default": listener}, "plugins": plugins}


@contextlib.asynccontextmanager
async def embedded_broker(
    port: int,
    *,
    password_file: Path | None = None,
    certfile: Path | None = None,
    keyfile: Path | None = None,
) -> AsyncIterator[None]:
    """An amqtt broker listening on 127.0.0.1:``port`` for the lifetime of the block."""
    from amqtt.broker import Broker

    for name in BROKER_LOGGERS:
        logging.getLogger(name).setLevel(logging.ERROR)
    for path in (password_file, certfile, keyfile):
        if path is not None and not path.is_file():
            raise OSError(2, "no such file", str(path))
    cfg = broker_config(port, password_file=password_file, certfile=certfile, keyfile=keyfile)
    broker = Broker(cfg)
    await broker.start()
    try:
        yield
    finally:
        await broker.shutdown()


async def _serve(args: argparse.Namespace) -> None:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    from companion.fly.parent import watch_parent

    watch_parent(stop.set)  # a broker of `iapf run` ends with it
    port = args.port
    async with embedded_broker(port, password_file=args.password_file, certfile=args.cert,
                               keyfile=args.key):  # fmt: skip
        print(f"broker {'mqtts' if args.cert else 'mqtt'}://127.0.0.1:{port}", flush=True)
        print("READY", flush=True)
        await stop.wait()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m companion.swarm.broker")
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--password-file", type=Path, default=None, help="USER:ARGON2-HASH lines")
    ap.add_argument("--cert", type=Path, default=None, help="TLS certificate (PEM)")
    ap.add_argument("--key", type=Path, default=None, help="TLS key (PEM)")
    args = ap.parse_args(argv)
    if (args.cert is None) != (args.key is None):
        print("broker: --cert and --key go together", file=sys.stderr)
        return 2
    try:
        asyncio.run(_serve(args))
    except OSError as exc:
        where = exc.filename or f"127.0.0.1:{args.port}"
        print(f"broker: cannot serve on {where} ({exc.strerror})", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
