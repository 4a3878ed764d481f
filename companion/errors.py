"""The companion's exception tree.

IapfError                       base of everything this package raises on purpose
├── UsageError                  you misused it: bad CLI arguments, a bad connection URL
├── MissionError                a mission file is malformed (names file, field, expectation)
├── PeerError                   a peer (autopilot, broker, neighbour) sent something wrong
│   └── MalformedMessage        bytes that do not decode: dropped and counted, never fatal
├── CommandRejected             the autopilot refused a command (carries the MAVLink result)
├── WaitTimeout                 a deadline passed; the message names what was awaited
└── ResourceFailed              a resource's own background loop failed; the resource is dead
    ├── LinkLost                the vehicle link (its transport or heartbeat loop) is gone
    └── BusFailed               the swarm bus's loop failed (not a broker outage: that is
                                retried); raised to its owner instead of cancelling it
"""

from __future__ import annotations


class IapfError(Exception):
    """Base of every error this package raises on purpose."""


class UsageError(IapfError):
    """The caller misused the tool (arguments, URLs, options)."""


class MissionError(IapfError):
    """A mission file is malformed. ``problems`` holds one line per problem."""

    def __init__(self, path: str, problems: list[str]) -> None:
        self.path = path
        self.problems = list(problems)
        super().__init__("\n".join(f"{path}: {p}" for p in self.problems))


class PeerError(IapfError):
    """A peer sent something this side cannot use."""


class MalformedMessage(PeerError):
    """Bytes from a peer that do not decode as the expected message (or are not signed by whom
    they must be). ``reason`` is a short counter name: ``invalid`` (a field), ``not_json``,
    ``too_large``, ``too_deep``, or one of the signature checks' (``unsigned``, ...)."""

    def __init__(self, message: str, *, reason: str = "invalid") -> None:
        super().__init__(message)
        self.reason = reason


class CommandRejected(IapfError):
    """The autopilot answered a command with a result other than ACCEPTED."""

    def __init__(self, command: str, result: int, result_name: str, peer: str = "") -> None:
        self.command = command
        self.result = result
        self.result_name = result_name
        self.peer = peer
        where = f" by {peer}" if peer else ""
        super().__init__(f"{command} refused{where}: {result_name} ({result})")


class WaitTimeout(IapfError):
    """A deadline passed before the awaited condition held."""


class ResourceFailed(IapfError):
    """A background loop of a resource (link, bus) failed; its owner gets this error from
    the resource's next call, never a cancellation of its own task."""


class LinkLost(ResourceFailed):
    """The vehicle link is unusable: its transport closed or failed, or its loop did."""


class BusFailed(ResourceFailed):
    """The swarm bus's loop failed with something other than a broker outage."""
