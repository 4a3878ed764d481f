"""What a companion or operator tool is told about security, turned into a bus's BusAuth."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

from companion.errors import UsageError
from companion.security.envelope import BusAuth, Signer
from companion.security.keys import (
    OPERATOR,
    SWARM_KEYS,
    load_private_key,
    load_swarm_keys,
    private_key_path,
    raw_public,
)
from companion.swarm.url import BrokerUrl, parse_broker_url


@dataclass(frozen=True, slots=True)
class SecurityOptions:
    """``key_file``: this sender's private key; ``swarm_keys_file``: the public keys by id;
    ``insecure``: fly unsigned (then both must be None)."""

    key_file: Path | None = None
    swarm_keys_file: Path | None = None
    insecure: bool = False

    @property
    def signed(self) -> bool:
        return not self.insecure


@dataclass(frozen=True, slots=True)
class BrokerOptions:
    """TLS files and a credentials file for the broker (docs/security.md)."""

    ca_file: Path | None = None
    cert_file: Path | None = None
    key_file: Path | None = None
    credentials_file: Path | None = None

    def parse(self, url: str) -> BrokerUrl:
        return parse_broker_url(
            url,
            ca_file=self.ca_file,
            cert_file=self.cert_file,
            key_file=self.key_file,
            credentials_file=self.credentials_file,
        )

    def argv(self) -> list[str]:
        """The same options for a child `iapf companion`."""
        out: list[str] = []
        for flag, value in (
            ("--broker-ca", self.ca_file),
            ("--broker-cert", self.cert_file),
            ("--broker-key", self.key_file),
            ("--broker-credentials", self.credentials_file),
        ):
            if value is not None:
                out += [flag, str(value)]
        return out


def add_broker_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--broker-ca",
        type=Path,
        default=None,
        metavar="FILE",
        help="mqtts: CA certificate that signed the broker's (default: system CAs)",
    )
    p.add_argument(
        "--broker-cert",
        type=Path,
        default=None,
        metavar="FILE",
        help="mqtts: client certificate (PEM), for brokers that require one",
    )
    p.add_argument(
        "--broker-key",
        type=Path,
        default=None,
        metavar="FILE",
        help="mqtts: the client certificate's key (PEM)",
    )
    p.add_argument("--broker-credentials", type=Path, default=None, metavar="FILE",
                   help="file with one line USER:PASSWORD for the broker (or env "
                   "IAPF_BROKER_USERNAME / IAPF_BROKER_PASSWORD, or the URL)")  # fmt: skip


def broker_options(args: argparse.Namespace) -> BrokerOptions:
    return BrokerOptions(args.broker_ca, args.broker_cert, args.broker_key, args.broker_credentials)


def resolve(
    keys_dir: Path | None, key: Path | None, swarm_keys: Path | None, owner: str, insecure: bool
) -> SecurityOptions:
    """--keys DIR stands for --key DIR/<owner>.key --swarm-keys DIR/swarm.keys."""
    if insecure:
        if keys_dir or key or swarm_keys:
            raise UsageError("--insecure does not go with --keys / --key / --swarm-keys")
        return SecurityOptions(insecure=True)
    if keys_dir is not None:
        key = key or private_key_path(keys_dir, owner)
        swarm_keys = swarm_keys or keys_dir / SWARM_KEYS
    if key is None or swarm_keys is None:
        raise UsageError(
            "the swarm bus is signed: give --keys DIR (RUN/keys of the `iapf run` or `iapf fly` "
            "that flies it, or the folder `iapf security keys` wrote), or --key FILE and "
            "--swarm-keys FILE; --insecure flies unsigned (anyone on the broker can steer)"
        )
    return SecurityOptions(key, swarm_keys)


def bus_auth(opts: SecurityOptions, owner: str, ids: tuple[str, ...]) -> BusAuth | None:
    """The signer of ``owner`` (a vehicle id or ``operator``) and the swarm's keys, checked:
    the key file must hold the public key listed for ``owner``, and every id must be listed."""
    if opts.insecure:
        return None
    assert opts.key_file is not None and opts.swarm_keys_file is not None
    keys = load_swarm_keys(opts.swarm_keys_file)
    missing = [i for i in (*ids, OPERATOR) if i not in keys]
    if missing:
        raise UsageError(f"{opts.swarm_keys_file}: no key for {', '.join(missing)}")
    private = load_private_key(opts.key_file)
    if raw_public(private.public_key()) != raw_public(keys[owner]):
        raise UsageError(
            f"{opts.key_file}: not {owner}'s key (its public key is not the one "
            f"{opts.swarm_keys_file} lists for {owner})"
        )
    return BusAuth(Signer(owner, private), keys)


def listener_auth(swarm_keys: Path) -> BusAuth:
    """A receiver with no key of its own (the `iapf run` live view)."""
    return BusAuth(None, load_swarm_keys(swarm_keys))
