"""Swarm bus security: signed envelopes (pure), and a real mosquitto with password file, ACL, TLS."""

from __future__ import annotations

import asyncio
import datetime
import getpass
import ipaddress
import os
import secrets
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import aiomqtt
import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from cryptography.x509.oid import NameOID

from companion.errors import MalformedMessage
from companion.security.config import SecurityOptions, bus_auth
from companion.security.envelope import Signer, Verifier
from companion.security.keys import OPERATOR, generate
from companion.security.mosquitto import write_mosquitto_files
from companion.swarm import codec
from companion.swarm.bus import SwarmBus, parse_broker_url
from companion.swarm.codec import StateMsg
from companion.swarm.topics import Topics
from tests.companion.conftest import Mosquitto, _port_open
from tests.support import free_tcp_port, mosquitto_binary, wait_until

IDS = ("L", "F1", "F2")
TOPICS = Topics("sec")


def state(vid: str, t: float, seq: int = 1) -> StateMsg:
    return StateMsg(vid, seq, t, (1.0, 2.0, 3.0), (0.5, 0.0, 0.0), "go", True, False, None)


# -- the envelope, no I/O ------------------------------------------------------------------


def test_envelope_accepts_the_topics_vehicle_only_once_and_in_order() -> None:
    lk, fk = Ed25519PrivateKey.generate(), Ed25519PrivateKey.generate()
    v = Verifier({"L": lk.public_key(), "F1": fk.public_key()})
    lead = Signer("L", lk, boot_ms=1000)
    topic = TOPICS.state("L")
    p1 = lead.seal(topic, codec.state_body(state("L", 1.0)))
    p2 = lead.seal(topic, codec.state_body(state("L", 2.0)))
    assert codec.state_from(v.open(topic, "L", p2, "state")).t_s == 2.0

    def reason(topic: str, key_id: str, payload: bytes) -> str:
        with pytest.raises(MalformedMessage) as info:
            v.open(topic, key_id, payload, "state")
        return info.value.reason

    assert reason(topic, "L", p1) == "replay", "older than the last one on the topic"
    assert reason(topic, "L", p2) == "replay", "the same message again"
    # F1's key cannot speak for L; L's message does not verify on another topic
    forged = Signer("F1", fk).seal(topic, codec.state_body(state("L", 3.0)))
    assert reason(topic, "L", forged) == "bad_signature"
    p3 = lead.seal(topic, codec.state_body(state("L", 3.0)))
    assert reason(TOPICS.state("F1"), "F1", p3) == "bad_signature"
    tampered = p3.replace(b'"t":3.0', b'"t":9.0')
    assert reason(topic, "L", tampered) == "bad_signature"
    assert reason(topic, "L", codec.encode_state(state("L", 4.0))) == "unsigned"
    assert reason(topic, "F2", p3) == "unknown_sender"
    assert reason(topic, "L", b"[" * 100_000) == "too_large"
    # a restart is a later boot: its counter starts again
    again = Signer("L", lk, boot_ms=2000).seal(topic, codec.state_body(state("L", 0.5)))
    assert codec.state_from(v.open(topic, "L", again, "state")).t_s == 0.5


def test_last_will_signed_at_connect_is_accepted_after_later_statuses() -> None:
    key = Ed25519PrivateKey.generate()
    v = Verifier({"F1": key.public_key()})
    s = Signer("F1", key)
    topic = TOPICS.status("F1")
    will = s.seal(topic, codec.status_body(codec.StatusMsg("F1", False, "go", None, "lost")),
                  will=True)  # fmt: skip
    for k in range(3):
        body = codec.status_body(codec.StatusMsg("F1", True, "go", float(k)))
        v.open(topic, "F1", s.seal(topic, body), "status")
    assert codec.status_from(v.open(topic, "F1", will, "status")).detail == "lost"
    with pytest.raises(MalformedMessage, match="replay"):
        v.open(topic, "F1", will, "status")


# -- a real mosquitto: password file, per-vehicle ACL, TLS -----------------------------------


@dataclass
class SecureBroker:
    port: int
    ca: Path
    creds: Path  # folder of <user> files: USER:PASSWORD
    keys: Path

    def url(self, user: str | None = None) -> str:
        return f"mqtts://{user + '@' if user else ''}127.0.0.1:{self.port}"


def _tls_files(folder: Path) -> tuple[Path, Path, Path]:
    """A test CA and a server certificate for 127.0.0.1 signed by it."""
    now = datetime.datetime.now(datetime.UTC)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "iapf test CA")])
    ca = (
        x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name)
        .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(ca_key, hashes.SHA256())
    )  # fmt: skip
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "127.0.0.1")]))
        .issuer_name(ca_name).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
                       critical=False)
        .sign(ca_key, hashes.SHA256())
    )  # fmt: skip
    paths = folder / "ca.pem", folder / "server.pem", folder / "server.key"
    paths[0].write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    paths[1].write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    paths[2].write_bytes(
        key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                          serialization.NoEncryption())
    )  # fmt: skip
    paths[2].chmod(0o644)  # mosquitto may drop privileges before reading it
    return paths


@pytest.fixture(scope="module")
def secure_broker(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SecureBroker]:
    binary = mosquitto_binary()
    if binary is None:
        why = "mosquitto not found (PATH, /usr/sbin): the ACL/TLS integration test needs it"
        if os.environ.get("IAPF_REQUIRE_MOSQUITTO"):  # CI installs it: a skip there is a failure
            pytest.fail(why)
        pytest.skip(why)
    folder = tmp_path_factory.mktemp("secure-broker")
    ca, cert, key = _tls_files(folder)
    port = free_tcp_port()
    write_mosquitto_files("sec", IDS, folder, port=port, cert=cert, cert_key=key,
                          token=secrets.token_urlsafe)  # fmt: skip
    keys = folder / "keys"
    generate(IDS, keys, mission="sec")
    conf = folder / "mosquitto.conf"
    # run as whoever runs the tests (as root, mosquitto would switch to its own user, which
    # cannot read the test's private temporary folder)
    conf.write_text(conf.read_text() + "user " + getpass.getuser() + "\n")
    log = folder / "mosquitto.log"
    with log.open("wb") as err:
        proc = subprocess.Popen([binary, "-c", str(conf)], stdout=err, stderr=err)
    deadline = time.monotonic() + 10.0
    while not _port_open(port):
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            proc.wait()
            raise RuntimeError(
                f"mosquitto with the written config did not start: {log.read_text()}"
            )
        time.sleep(0.02)
    try:
        yield SecureBroker(port, ca, folder / "credentials", keys)
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def _bus(b: SecureBroker, vid: str, sources: list[str], **kw: object) -> SwarmBus:
    url = parse_broker_url(b.url(), ca_file=b.ca, credentials_file=b.creds / vid)
    auth = bus_auth(SecurityOptions(b.keys / f"{vid}.key", b.keys / "swarm.keys"), vid, IDS)
    return SwarmBus(url, TOPICS, vid, sources, auth=auth, vehicles=IDS, **kw)  # type: ignore[arg-type]


async def test_signed_bus_over_tls_with_passwords_and_acl(secure_broker: SecureBroker) -> None:
    b = secure_broker
    limit = {"L": 1000.0}  # the follower's view: L's states may carry times up to this
    async with (
        _bus(b, "L", ["F1"]) as lead,
        _bus(b, "F1", ["L"], future_limit=lambda vid: limit.get(vid)) as fol,
    ):
        assert await lead.wait_connected(10.0) and await fol.wait_connected(10.0)
        t = 100.0

        def flowing() -> bool:
            nonlocal t
            t += 0.1
            lead.publish_state(state("L", t))
            return "L" in fol.neighbours and fol.neighbours["L"].t_s > 100.0

        await wait_until(flowing, 10.0, "F1 hears L's signed state over TLS")
        # a state stamped past what L's clock offset allows is dropped: it does not hold back
        # the real ones (they would all be "out of order" after it)
        lead.publish_state(state("L", 1e6))
        await wait_until(lambda: fol.counters["dropped_future"] >= 1, 10.0, "future dropped")
        await wait_until(flowing, 10.0, "L's real states still taken after the future one")
        assert fol.neighbours["L"].t_s < 1000.0

        # F1's broker user may not publish on L's topic nor the command topic (the ACL): a
        # watcher sees F1's allowed message after them, and none of them before it
        seen: list[str] = []
        url = {u: parse_broker_url(b.url(), ca_file=b.ca, credentials_file=b.creds / u)
               for u in ("F1", "F2")}  # fmt: skip

        def client(u: str) -> aiomqtt.Client:
            return aiomqtt.Client("127.0.0.1", b.port, username=url[u].username,
                                  password=url[u].password, tls_context=url[u].tls_context(),
                                  identifier=f"test-{u}-{secrets.token_hex(4)}")  # fmt: skip

        async with client("F2") as watcher, client("F1") as f1_raw:
            for topic in (TOPICS.cmd, TOPICS.state("L"), TOPICS.state("F1")):
                await watcher.subscribe(topic, qos=1)

            async def watch() -> None:
                async for m in watcher.messages:
                    seen.append(str(m.topic))

            async with asyncio.TaskGroup() as tg:
                w = tg.create_task(watch())
                land = b'{"ver":1,"kind":"cmd","cmd":"land","from":"operator"}'
                await f1_raw.publish(TOPICS.cmd, land, qos=1)
                await f1_raw.publish(TOPICS.state("L"), codec.encode_state(state("L", 1)), qos=1)
                await f1_raw.publish(TOPICS.state("F1"), b"marker", qos=1)
                await wait_until(lambda: TOPICS.state("F1") in seen, 10.0, "F1's own topic")
                w.cancel()
        assert TOPICS.cmd not in seen, "the ACL let a vehicle publish a command"
        before = seen.index(TOPICS.state("F1"))
        assert all(t != TOPICS.state("L") for t in seen[:before]), "F1 published as L"
        # the operator's signed command gets through
        op = _operator_bus(b)
        async with op:
            assert await op.wait_connected(10.0)
            await op.publish_command(codec.CommandMsg("hold", OPERATOR))
        await wait_until(lambda: bool(fol._commands), 10.0, "the operator's signed hold")
        assert [c.command for c in fol.take_commands()] == ["hold"]
        assert lead.counters["connects"] == 1 and fol.counters["connects"] == 1


def _operator_bus(b: SecureBroker) -> SwarmBus:
    url = parse_broker_url(b.url(), ca_file=b.ca, credentials_file=b.creds / OPERATOR)
    opts = SecurityOptions(b.keys / "operator.key", b.keys / "swarm.keys")
    return SwarmBus(url, TOPICS, OPERATOR, [], auth=bus_auth(opts, OPERATOR, IDS))


async def test_broker_refuses_strangers_and_wrong_passwords(secure_broker: SecureBroker) -> None:
    b = secure_broker
    good = parse_broker_url(b.url(), ca_file=b.ca, credentials_file=b.creds / "L")
    for user, password in ((None, None), ("L", "wrong"), ("nobody", "x")):
        with pytest.raises(aiomqtt.MqttError):
            async with aiomqtt.Client("127.0.0.1", b.port, username=user, password=password,
                                      tls_context=good.tls_context(), timeout=5.0):  # fmt: skip
                pass
    # a plain (not TLS) connection to the TLS listener goes nowhere either
    with pytest.raises(aiomqtt.MqttError):
        async with aiomqtt.Client("127.0.0.1", b.port, username="L", password=good.password,
                                  timeout=3.0):  # fmt: skip
            pass
    await asyncio.sleep(0)


def test_password_never_shows_in_urls_or_errors() -> None:
    url = parse_broker_url("mqtts://op:s3cret@broker.example:8883")
    assert url.password == "s3cret"
    assert "s3cret" not in str(url) and "s3cret" not in repr(url) and "s3cret" not in url.public
    from companion.errors import UsageError

    with pytest.raises(UsageError) as info:
        parse_broker_url("mqtts://op:s3cret@broker.example")
    assert "s3cret" not in str(info.value)


async def test_embedded_broker_with_password_file_and_tls(tmp_path: Path) -> None:
    from pwdlib import PasswordHash
    from pwdlib.hashers.argon2 import Argon2Hasher

    from companion.swarm.broker import embedded_broker

    ca, cert, key = _tls_files(tmp_path)
    pw = tmp_path / "passwords"
    pw.write_text(f"L:{PasswordHash((Argon2Hasher(),)).hash('pw-of-L')}\n")
    port = free_tcp_port()
    async with embedded_broker(port, password_file=pw, certfile=cert, keyfile=key):
        good = parse_broker_url(f"mqtts://L:pw-of-L@127.0.0.1:{port}", ca_file=ca)
        async with SwarmBus(good, TOPICS, "L", []) as bus:
            assert await bus.wait_connected(10.0)
        for user, password in ((None, None), ("L", "wrong")):
            with pytest.raises(aiomqtt.MqttError):
                async with aiomqtt.Client("127.0.0.1", port, username=user, password=password,
                                          tls_context=good.tls_context(), timeout=5.0):  # fmt: skip
                    pass


def test_run_passes_broker_credentials_in_the_environment_only(tmp_path: Path) -> None:
    from companion.fly.supervisor import RunOptions, Supervisor
    from companion.mission import load_mission

    root = Path(__file__).resolve().parents[2]
    mission = load_mission(root / "missions" / "demo.yaml")
    opts = RunOptions(mission_path=root / "missions" / "demo.yaml", out_dir=tmp_path / "run",
                      broker="mqtts://op:s3cret@127.0.0.1:8883")  # fmt: skip
    sup = Supervisor(mission, opts)
    argv = sup._security_argv()
    url_arg = sup._broker_arg(opts.broker or "")
    assert "s3cret" not in " ".join([*argv, url_arg]) and url_arg == "mqtts://127.0.0.1:8883"
    assert sup._child_env is not None
    assert sup._child_env["IAPF_BROKER_USERNAME"] == "op"
    assert sup._child_env["IAPF_BROKER_PASSWORD"] == "s3cret"
    # and signs by default, with fresh keys in the run folder
    assert argv[-2:] == ["--keys", str(tmp_path / "run" / "keys")]
    assert (tmp_path / "run" / "keys" / "swarm.keys").is_file()


def test_security_mosquitto_command_writes_hashed_passwords(tmp_path: Path) -> None:
    root = Path(__file__).resolve().parents[2]
    r = subprocess.run(
        [sys.executable, "-m", "companion", "security", "mosquitto",
         str(root / "missions" / "demo.yaml"), "--out", str(tmp_path / "m")],
        capture_output=True, text=True, cwd=root, timeout=60,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    creds = {u: (tmp_path / "m" / "credentials" / u).read_text().strip() for u in (*IDS, OPERATOR)}
    hashed = (tmp_path / "m" / "passwords").read_text()
    for user, line in creds.items():
        password = line.split(":", 1)[1]
        assert len(password) >= 20 and password not in hashed and password not in r.stdout
        assert f"{user}:$7$101$" in hashed
        assert (tmp_path / "m" / "credentials" / user).stat().st_mode & 0o077 == 0
    acl = (tmp_path / "m" / "acl").read_text()
    assert "user F1\ntopic write iapf/demo/F1/state\ntopic write iapf/demo/F1/status\n" in acl


async def test_future_stamped_state_cannot_freeze_an_unsigned_bus(mosquitto: Mosquitto) -> None:
    """Even with --insecure, the issue's attack (one leader state 10^6 s ahead, after which
    every real state was out of order) is dropped as ``future``."""
    b = parse_broker_url(mosquitto.url)
    now = {"t": 100.0}
    async with (
        SwarmBus(b, TOPICS, "L", ["F1"]) as lead,
        SwarmBus(b, TOPICS, "F1", ["L"], future_limit=lambda vid: now["t"] + 2.0) as fol,
    ):
        assert await lead.wait_connected(10.0) and await fol.wait_connected(10.0)

        def flowing() -> bool:
            now["t"] += 0.1
            lead.publish_state(state("L", now["t"]))
            return "L" in fol.neighbours and fol.neighbours["L"].t_s >= now["t"] - 1.0

        await wait_until(flowing, 10.0, "L's states flow")
        async with aiomqtt.Client(b.host, b.port) as raw:
            await raw.publish(
                TOPICS.state("L"), codec.encode_state(state("L", now["t"] + 1e6)), qos=1
            )
        await wait_until(lambda: fol.counters["dropped_future"] == 1, 10.0, "future dropped")
        start = now["t"]
        await wait_until(lambda: flowing() and now["t"] > start + 1.0, 10.0, "still flowing")
        assert fol.counters["out_of_order"] == 0
