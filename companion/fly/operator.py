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
from companion.security.envelope import Signer
from companion.security.keys import OPERATOR
from companion.swarm import codec
from companion.swarm.codec import Command, CommandMsg
from companion.swarm.topics import Topics
from companion.swarm.url import BrokerUrl, client_id

# What each live-view key sends (shown on screen beside the table).
KEYS: dict[str, Command] = {"h": "hold", "c": "resume", "l": "land", "r": "rtl"}


def key_help() -> str:
    """One line naming the keys of the live view."""
    keys = "  ".join(f"{k} {cmd}" for k, cmd in KEYS.items())
    return f"keys: {keys}  (every vehicle)   Ctrl-C: stop, every vehicle holds"


def operator_command(
    command: Command, vehicle: str | None = None, *, signed: bool = False
) -> CommandMsg:
    """A command from this operator, stamped with the UNIX time: on a signed bus from
    ``operator`` (the key that signs it), else from user@host."""
    who = OPERATOR if signed else f"{os.environ.get('USER', 'operator')}@{os.uname().nodename}"
    return CommandMsg(command, who[:64], round(time.time(), 3), vehicle=vehicle)


async def send_command(
    broker: BrokerUrl,
    mission: str,
    cmd: CommandMsg,
    *,
    signer: Signer | None = None,
    timeout_s: float = 5.0,
) -> None:
    """Publish ``cmd`` to ``mission``'s swarm, sealed by ``signer`` (the operator's key) on a
    signed bus, and wait for the broker's PUBACK.

    Raises PeerError naming the broker when it cannot be reached within ``timeout_s``.
    """
    topic = Topics(mission).cmd
    body = codec.command_body(cmd)
    payload = codec.dumps(body) if signer is None else signer.seal(topic, body)
    try:
        async with asyncio.timeout(timeout_s):
            async with aiomqtt.Client(
                broker.host,
                broker.port,
                identifier=client_id("iapf", mission, OPERATOR),
                username=broker.username,
                password=broker.password,
                tls_context=broker.tls_context(),
                timeout=timeout_s,
            ) as client:
                await client.publish(topic, payload, qos=1)
    except TimeoutError:
        raise PeerError(f"broker {broker}: no answer within {timeout_s:g} s") from None
    except aiomqtt.MqttError as exc:
        raise PeerError(f"broker {broker}: {exc}") from None
