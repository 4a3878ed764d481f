"""The broker address and its credentials: mqtt:// or mqtts:// (TLS), never printed with a password.

``mqtt[s]://[USER[:PASSWORD]@]HOST:PORT``. The username and password may instead come from a
credentials file (one line ``USER:PASSWORD``) or the environment (``IAPF_BROKER_USERNAME``,
``IAPF_BROKER_PASSWORD``); the URL wins, then the file, then the environment. ``str()`` of a
BrokerUrl and every error message show the username at most.
"""

from __future__ import annotations

import os
import re
import secrets
import ssl
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from urllib.parse import unquote

from companion.errors import UsageError

ENV_USERNAME = "IAPF_BROKER_USERNAME"
ENV_PASSWORD = "IAPF_BROKER_PASSWORD"
_BROKER = re.compile(
    r"^(?P<scheme>mqtts?)://(?:(?P<user>[^:@/\s]+)(?::(?P<password>[^@/\s]*))?@)?"
    r"(?P<host>[A-Za-z0-9.\-]+):(?P<port>\d{1,5})$"
)
_REDACT = re.compile(r"(://[^:@/\s]+):[^@/\s]*@")


@dataclass(frozen=True, slots=True)
class BrokerUrl:
    host: str
    port: int
    tls: bool = False
    username: str | None = None
    password: str | None = field(default=None, repr=False)
    ca_file: Path | None = None  # TLS: the CA that signed the broker's certificate
    cert_file: Path | None = None  # TLS client certificate (optional) ...
    key_file: Path | None = None  # ... and its key

    def __str__(self) -> str:
        user = f"{self.username}@" if self.username else ""
        return f"{'mqtts' if self.tls else 'mqtt'}://{user}{self.host}:{self.port}"

    @property
    def public(self) -> str:
        """The URL without credentials (what may be passed on a command line)."""
        return f"{'mqtts' if self.tls else 'mqtt'}://{self.host}:{self.port}"

    def tls_context(self) -> ssl.SSLContext | None:
        if not self.tls:
            return None
        try:
            ctx = ssl.create_default_context(
                cafile=str(self.ca_file) if self.ca_file is not None else None
            )
            if self.cert_file is not None:
                key = str(self.key_file) if self.key_file is not None else None
                ctx.load_cert_chain(str(self.cert_file), key)
        except (OSError, ssl.SSLError) as exc:
            raise UsageError(f"broker TLS files: {exc}") from None
        return ctx


def redact(text: str) -> str:
    """``text`` with any password in a URL in it replaced by ***."""
    return _REDACT.sub(r"\1:***@", text)


def parse_broker_url(
    text: str,
    *,
    ca_file: Path | None = None,
    cert_file: Path | None = None,
    key_file: Path | None = None,
    credentials_file: Path | None = None,
    env: Mapping[str, str] | None = None,
) -> BrokerUrl:
    m = _BROKER.match(text)
    if m is None or not 0 < int(m["port"]) < 65536:
        raise UsageError(
            f"broker URL {redact(text)!r}: expected mqtt://HOST:PORT or "
            "mqtts://[USER[:PASSWORD]@]HOST:PORT"
        )
    tls = m["scheme"] == "mqtts"
    if not tls and (ca_file or cert_file or key_file):
        raise UsageError("--broker-ca / --broker-cert / --broker-key need an mqtts:// broker")
    if key_file is not None and cert_file is None:
        raise UsageError("--broker-key goes with --broker-cert")
    url = BrokerUrl(m["host"], int(m["port"]), tls, ca_file=ca_file, cert_file=cert_file,
                    key_file=key_file)  # fmt: skip
    user = unquote(m["user"]) if m["user"] else None
    password = unquote(m["password"]) if m["password"] is not None else None
    if user is None and credentials_file is not None:
        user, password = read_credentials(credentials_file)
    if user is None:
        env = os.environ if env is None else env
        user = env.get(ENV_USERNAME) or None
        password = env.get(ENV_PASSWORD) if user else None
    return replace(url, username=user, password=password)


def read_credentials(path: Path) -> tuple[str, str]:
    """(user, password) from a file holding one line ``USER:PASSWORD``."""
    try:
        line = path.read_text(encoding="utf-8").strip().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        why = exc.strerror if isinstance(exc, OSError) else "not UTF-8 text"
        raise UsageError(f"{path}: cannot read the broker credentials ({why})") from None
    user, sep, password = line[0].partition(":") if line else ("", "", "")
    if not sep or not user:
        raise UsageError(f"{path}: expected one line USER:PASSWORD")
    return user, password


def client_id(prefix: str, mission: str, name: str) -> str:
    """An MQTT client id that names its owner but cannot be guessed (a random suffix): a
    stranger cannot knock a vehicle off the broker by connecting with its id."""
    return f"{prefix}-{mission}-{name}-{secrets.token_hex(6)}"
