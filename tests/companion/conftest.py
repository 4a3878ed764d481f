"""Fixtures for the companion tests: real brokers (mosquitto, embedded amqtt) on loopback."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.support import free_tcp_port, mosquitto_binary


def _port_open(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


@dataclass
class Mosquitto:
    """A mosquitto instance on 127.0.0.1:port that a test may stop and start again."""

    port: int
    conf: Path
    binary: str = "mosquitto"
    proc: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"mqtt://127.0.0.1:{self.port}"

    def start(self) -> None:
        self.proc = subprocess.Popen(
            [self.binary, "-c", str(self.conf)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        deadline = time.monotonic() + 10.0
        while not _port_open(self.port):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"mosquitto did not start on port {self.port}")
            time.sleep(0.02)

    def stop(self) -> None:
        if self.proc is not None:
            self.proc.terminate()
            self.proc.wait(timeout=10)
            self.proc = None


@pytest.fixture(scope="module")
def mosquitto(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Mosquitto]:
    binary = mosquitto_binary()
    if binary is None:
        why = (
            "mosquitto not found (PATH, /usr/sbin): this test needs a second, independent "
            "broker; install it (apt install mosquitto) to run it"
        )
        if os.environ.get("IAPF_REQUIRE_MOSQUITTO"):  # CI installs it: a skip there is a failure
            pytest.fail(why)
        pytest.skip(why)
    port = free_tcp_port()
    conf = tmp_path_factory.mktemp("mosquitto") / "mosquitto.conf"
    conf.write_text(f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\n")
    m = Mosquitto(port, conf, binary)
    m.start()
    try:
        yield m
    finally:
        m.stop()


@pytest.fixture
def amqtt_broker() -> Iterator[str]:
    """The embedded broker as `iapf run` starts it: its own process, ready once it says READY
    (in a process of its own, its connections end with it; amqtt in the test's own process
    leaves a connection of a client that failed to the garbage collector)."""
    port = free_tcp_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "companion.swarm.broker", "--port", str(port)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            if line.strip() == "READY":
                break
        else:
            raise RuntimeError(f"embedded broker did not start: {proc.communicate()[1].strip()}")
        yield f"mqtt://127.0.0.1:{port}"
    finally:
        proc.terminate()
        try:
            proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
