"""Connection URLs in MAVSDK's style (udpin://, udpout://, tcpout://, serial://) or pymavlink's."""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

from companion.errors import UsageError

Scheme = Literal["udpin", "udpout", "tcpout", "serial"]

_HOST_PORT = re.compile(r"^(?P<host>[A-Za-z0-9.\-]*):(?P<port>\d{1,5})$")
_SERIAL = re.compile(r"^(?P<dev>/[^:]+)(?::(?P<baud>\d+))?$")
_PYMAVLINK_SERIAL = re.compile(r"^(?P<dev>/[^:,]+)(?:,(?P<baud>\d+))?$")
# pymavlink / MAVProxy prefixes (mavutil.mavlink_connection) -> our schemes: udp: listens
# like udpin:, tcp: connects like tcpout:.
_PYMAVLINK = {"udp": "udpin", "udpin": "udpin", "udpout": "udpout", "tcp": "tcpout"}


@dataclass(frozen=True, slots=True)
class LinkUrl:
    """A parsed connection URL.

    udpin://HOST:PORT   listen on HOST:PORT, answer whoever sends (PX4 SITL / emulator style)
    udpout://HOST:PORT  send to HOST:PORT from an ephemeral port
    tcpout://HOST:PORT  connect to a TCP server (ArduPilot SITL, MAVProxy, mavlink-router)
    serial://DEV:BAUD   a tty (telemetry radio, USB autopilot)

    pymavlink's and MAVProxy's forms mean the same: udp:HOST:PORT and udpin:HOST:PORT
    (udpin://), udpout:HOST:PORT, tcp:HOST:PORT (tcpout://), /dev/DEVICE[,BAUD] (serial://).
    """

    scheme: Scheme
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 57600

    def __str__(self) -> str:
        if self.scheme == "serial":
            return f"serial://{self.device}:{self.baud}"
        return f"{self.scheme}://{self.host}:{self.port}"


def parse_link_url(text: str) -> LinkUrl:
    """Parse ``text``; raise UsageError naming the URL and the expected forms."""
    expected = (
        "expected udpin://HOST:PORT, udpout://HOST:PORT, tcpout://HOST:PORT, "
        "serial:///dev/DEVICE:BAUD, or pymavlink's udp:HOST:PORT, udpout:HOST:PORT, "
        "tcp:HOST:PORT, /dev/DEVICE,BAUD"
    )
    scheme, sep, rest = text.partition("://")
    if not sep:
        return _parse_pymavlink(text, expected)
    if scheme == "serial":
        m = _SERIAL.match(rest)
        if m is None:
            raise UsageError(f"connection URL {text!r}: {expected}")
        baud = int(m["baud"]) if m["baud"] else 57600
        return LinkUrl("serial", device=m["dev"], baud=baud)
    if scheme not in ("udpin", "udpout", "tcpout"):
        raise UsageError(f"connection URL {text!r}: unknown scheme {scheme!r}; {expected}")
    m = _HOST_PORT.match(rest)
    if m is None:
        raise UsageError(f"connection URL {text!r}: {expected}")
    port = int(m["port"])
    if not 0 < port < 65536:
        raise UsageError(f"connection URL {text!r}: port must be 1..65535 (got {port})")
    host = m["host"] or ("0.0.0.0" if scheme == "udpin" else "127.0.0.1")
    return LinkUrl(scheme, host=host, port=port)  # type: ignore[arg-type]


def _parse_pymavlink(text: str, expected: str) -> LinkUrl:
    """pymavlink's connection strings (no ``://``), as ``mavutil.mavlink_connection`` reads them."""
    m = _PYMAVLINK_SERIAL.match(text)
    if m is not None:
        return LinkUrl("serial", device=m["dev"], baud=int(m["baud"]) if m["baud"] else 57600)
    prefix, sep, rest = text.partition(":")
    if not sep or prefix not in _PYMAVLINK:
        raise UsageError(f"connection URL {text!r}: {expected}")
    try:
        return parse_link_url(f"{_PYMAVLINK[prefix]}://{rest}")
    except UsageError:
        raise UsageError(f"connection URL {text!r}: {expected}") from None
