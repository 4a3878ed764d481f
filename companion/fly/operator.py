"""The operator's side of the swarm bus: swarm commands from a laptop (no status, no will).

``send_command`` is the one place every operator command goes out (`iapf swarm`, the keys of
the live view); a command is published on ``iapf/<mission>/cmd`` with QoS 1, not retained,
so a companion started later never obeys an old command.
"""

from __future__ import annotations

import asyncio
import os
import time

import aiomqtt

from companion.errors import PeerError
from companion.swarm.bus import BrokerUrl
from companion.swarm.codec import Command, CommandMsg, encode_command
from companion.swarm.topics import Topics

# What each live-view key sends (shown on screen beside the table).
KEYS: dict[str, Command] = {"h": "hold", "c": "resume", "l": "land", "r": "rtl"}


def key_help() -> str:
    """One line naming the keys of the live view."""
    keys = "  ".join(f"{k} {cmd}" for k, cmd in KEYS.items())
    return f"keys: {keys}  (every vehicle)   Ctrl-C: stop, every vehicle holds"


def operator_command(command: Command, vehicle: str | None = None) -> CommandMsg:
    """A command from this operator (user@host), stamped with the UNIX time."""
    who = f"{os.environ.get('USER', 'operator')}@{os.uname().nodename}"[:64]
    return CommandMsg(command, who, round(time.time(), 3), vehicle=vehicle)


async def send_command(
    broker: BrokerUrl, mission: str, cmd: CommandMsg, *, timeout_s: float = 5.0
) -> None:
    """Publish ``cmd`` to ``mission``'s swarm and wait for the broker's PUBACK.

    Raises PeerError naming the broker when it cannot be reached within ``timeout_s``.
    """
    topic = Topics(mission).cmd
    ident = f"iapf-operator-{mission}-{os.getpid()}-{time.monotonic_ns() % 10**6}"
    try:
        async with asyncio.timeout(timeout_s):
            async with aiomqtt.Client(
                broker.host, broker.port, identifier=ident, timeout=timeout_s
            ) as client:
                await client.publish(topic, encode_command(cmd), qos=1)
    except TimeoutError:
        raise PeerError(f"broker {broker}: no answer within {timeout_s:g} s") from None
    except aiomqtt.MqttError as exc:
        raise PeerError(f"broker {broker}: {exc}") from None
