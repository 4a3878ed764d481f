"""Swarm bus messages and their versioned JSON encoding; decoding validates every field.

Decoding is hostile-input safe: a payload larger than ``MAX_PAYLOAD`` bytes or nested deeper
than ``MAX_DEPTH`` is refused before the JSON parser sees it, and every failure (bad UTF-8,
bad JSON, a number too long to convert, a missing or ill-typed field) raises
``MalformedMessage`` with a ``reason`` the bus counts by. Nothing else escapes a decoder.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from typing import Any, Literal

from companion.errors import MalformedMessage

VERSION = 1
MAX_PAYLOAD = 4096  # bytes; a signed state is about 450
MAX_DEPTH = 3  # our messages nest an object holding arrays: depth 2
# a JSON string (cut out whole, so brackets inside it do not count); every other byte but
# the brackets is dropped after it
_STRINGS = re.compile(rb'"(?:[^"\\]|\\.)*"')
_NOT_BRACKETS = bytes(b for b in range(256) if b not in b"[]{}")
_OPENING = frozenset(b"[{")
Vec3 = tuple[float, float, float]
Command = Literal["abort", "hold", "land", "rtl", "resume"]
COMMANDS: tuple[Command, ...] = ("abort", "hold", "land", "rtl", "resume")


@dataclass(frozen=True, slots=True)
class StateMsg:
    """A vehicle's state in the mission ENU frame, stamped with its swarm clock.

    t_s: sender's vehicle time on the swarm clock (UNIX seconds from SYSTEM_TIME when the
    autopilot has it) [s]; q_m / v_m_s: mission ENU [m], [m/s]; escape_axis: the latched
    rotating-field axis (unit vector) while the sender's escape field is active, else None;
    a_m_s2: the acceleration the sender commands, so receivers can extrapolate its state;
    q_ref_m / v_ref_m_s: the sender's reference (the ideal vehicle its autopilot tracks), on
    which receivers evaluate the formation law: the swarm of references is the paper's ideal
    model, and each real vehicle only tracks its own (a loop closed through every autopilot's
    lag would oscillate with the formation's stiffness).
    """

    vehicle_id: str
    seq: int
    t_s: float
    q_m: Vec3
    v_m_s: Vec3
    phase: str
    healthy: bool
    escape_active: bool
    escape_axis: Vec3 | None
    a_m_s2: Vec3 | None = None  # the acceleration it is commanding (mission ENU) [m/s^2]
    q_ref_m: Vec3 | None = None
    v_ref_m_s: Vec3 | None = None
    # the reference is the one at t_s + ref_ahead_s: a sender on a late link flies its
    # reference that far ahead of its measurement (the command delay), and receivers that
    # extrapolated it from t_s would couple the formation through a prediction of that length
    ref_ahead_s: float = 0.0
    # the sender's in-slot flag (StatusMsg.in_slot) judged at t_s: in lockstep the states are
    # the messages a step waits for, so a leader judges arrival on its followers' flags of the
    # same step, not on statuses that a loaded machine delivers later in simulated time
    in_slot: bool = False


@dataclass(frozen=True, slots=True)
class StatusMsg:
    """Retained liveness + phase. ``online`` False is the last-will (t_s None then)."""

    vehicle_id: str
    online: bool
    phase: str
    t_s: float | None
    detail: str = ""
    in_slot: bool = False  # follower within its slot tolerance / leader at its goal
    obstructed: bool = False  # follower settled off an obstructed slot (counts as in_slot)
    # the arming gate (issue 10): the digest of the mission the sender flies
    # (companion.mission.digest, 16 hex digits; "" before it says) and whether it passed its
    # own pre-arm checks (GPS, home, estimator, start position)
    digest: str = ""
    healthy: bool = False
    # where the sender was (mission ENU [m], its newest state's position when the status was
    # sent; None before it had one): whom to listen to beyond the graph (core.neighbourhood)
    q_m: Vec3 | None = None
    # what the sender measures of the clocks it hears: (vehicle, the 10th percentile of its
    # now - t_msg) [s], and its own link's one-way delay [s]; a receiver that finds itself in
    # it tells its clock offset from delay both ways (fly/clocks.py)
    clocks: tuple[tuple[str, float], ...] = ()
    delay_s: float = 0.0


MAX_CLOCKS = 128  # vehicles a status reports clocks of
MAX_CLOCK_S = 1.0e6  # |offset| a status may report [s] (about 11 days)
MAX_DELAY_S = 10.0  # link delay a status may report [s]
MAX_REF_AHEAD_S = 5.0  # a state's ref_ahead_s [s]


@dataclass(frozen=True, slots=True)
class CommandMsg:
    """A swarm command from an operator or the `iapf run` supervisor; ``vehicle`` None is for
    every vehicle, else for that one only (JSON "to")."""

    command: Command
    sender: str
    t_s: float | None = None
    vehicle: str | None = None


def _vec(v: Vec3 | None) -> list[float] | None:
    return None if v is None else [round(float(x), 4) for x in v]


def dumps(body: dict[str, Any]) -> bytes:
    """The wire form of a message object (compact JSON, no newline anywhere in it)."""
    return json.dumps(body, separators=(",", ":")).encode()


def encode_state(m: StateMsg) -> bytes:
    return dumps(state_body(m))


def encode_status(m: StatusMsg) -> bytes:
    return dumps(status_body(m))


def encode_command(m: CommandMsg) -> bytes:
    return dumps(command_body(m))


def state_body(m: StateMsg) -> dict[str, Any]:
    return {
        "ver": VERSION,
        "kind": "state",
        "id": m.vehicle_id,
        "seq": m.seq,
        "t": m.t_s,
        "q": _vec(m.q_m),
        "v": _vec(m.v_m_s),
        "phase": m.phase,
        "healthy": m.healthy,
        "esc": m.escape_active,
        "axis": _vec(m.escape_axis),
        "a": _vec(m.a_m_s2),
        "qr": _vec(m.q_ref_m),
        "vr": _vec(m.v_ref_m_s),
        "ra": round(m.ref_ahead_s, 4),
        "in_slot": m.in_slot,
    }


def status_body(m: StatusMsg) -> dict[str, Any]:
    body: dict[str, Any] = {
        "ver": VERSION,
        "kind": "status",
        "id": m.vehicle_id,
        "online": m.online,
    }
    body.update({"phase": m.phase, "t": m.t_s, "detail": m.detail, "in_slot": m.in_slot})
    body["obstructed"] = m.obstructed
    body["digest"] = m.digest
    body["healthy"] = m.healthy
    if m.q_m is not None:
        body["q"] = _vec(m.q_m)
    if m.clocks:
        body["clk"] = {vid: round(off, 4) for vid, off in m.clocks}
        body["dly"] = round(m.delay_s, 4)
    return body


def command_body(m: CommandMsg) -> dict[str, Any]:
    body = {"ver": VERSION, "kind": "cmd", "cmd": m.command, "from": m.sender, "t": m.t_s}
    if m.vehicle is not None:
        body["to"] = m.vehicle
    return body


def nesting_depth(payload: bytes, limit: int) -> int:
    """How deep ``payload``'s brackets nest outside JSON strings, counting stops past ``limit``
    (linear scans: the strings cut out and everything but the brackets dropped in C, then a
    loop over the few brackets left; no recursion, whatever the input). Every state a
    companion receives goes through here: scanning its tokens in Python (every key a string)
    was 5 % of a leader's CPU with 30 vehicles."""
    depth = deepest = 0
    for c in _STRINGS.sub(b"", payload).translate(None, _NOT_BRACKETS):
        if c in _OPENING:
            depth += 1
            if depth > deepest:
                deepest = depth
                if deepest > limit:
                    break
        else:
            depth -= 1
    return deepest


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not a number")


def load(payload: bytes, kind: str) -> dict[str, Any]:
    """The JSON object of a ``kind`` message, its size, depth, version and kind checked."""
    if len(payload) > MAX_PAYLOAD:
        raise MalformedMessage(
            f"{len(payload)} bytes: expected at most {MAX_PAYLOAD}", reason="too_large"
        )
    if nesting_depth(payload, MAX_DEPTH) > MAX_DEPTH:
        raise MalformedMessage(f"nested deeper than {MAX_DEPTH}", reason="too_deep")
    try:
        text = payload.decode("utf-8")
        obj = json.loads(text, parse_constant=_reject_constant)
    except UnicodeDecodeError:
        raise MalformedMessage("not UTF-8", reason="not_json") from None
    except (ValueError, RecursionError) as exc:  # RecursionError: belt and braces
        raise MalformedMessage(f"not JSON ({str(exc)[:80]})", reason="not_json") from None
    if not isinstance(obj, dict):
        raise MalformedMessage("expected a JSON object", reason="not_json")
    if obj.get("ver") != VERSION:
        raise MalformedMessage(f"ver: expected {VERSION} (got {_short(obj.get('ver'))})")
    if obj.get("kind") != kind:
        raise MalformedMessage(f"kind: expected {kind!r} (got {_short(obj.get('kind'))})")
    return obj


def _short(v: object) -> str:
    """``v`` for an error message, at most about 60 characters (never a whole payload)."""
    r = repr(v)
    return r if len(r) <= 60 else r[:57] + "..."


def _finite(x: object) -> bool:
    """A JSON number that converts to a finite float (a 400-digit integer does not)."""
    if isinstance(x, bool) or not isinstance(x, int | float):
        return False
    try:
        return math.isfinite(x)
    except OverflowError:
        return False


def _num(obj: dict[str, Any], key: str, *, optional: bool = False) -> float | None:
    v = obj.get(key)
    if v is None and optional:
        return None
    if not _finite(v):
        raise MalformedMessage(f"{key}: expected a finite number (got {_short(v)})")
    assert isinstance(v, int | float)
    return float(v)


def _vec3(obj: dict[str, Any], key: str, *, optional: bool = False) -> Vec3 | None:
    v = obj.get(key)
    if v is None and optional:
        return None
    if not isinstance(v, list) or len(v) != 3:
        raise MalformedMessage(f"{key}: expected 3 numbers (got {_short(v)})")
    out = []
    for x in v:
        if not _finite(x):
            raise MalformedMessage(f"{key}: expected 3 finite numbers (got {_short(v)})")
        assert isinstance(x, int | float)
        out.append(float(x))
    return (out[0], out[1], out[2])


def _str(obj: dict[str, Any], key: str) -> str:
    v = obj.get(key)
    if not isinstance(v, str) or len(v) > 64:
        raise MalformedMessage(f"{key}: expected a short string (got {_short(v)})")
    return v


def _bool(obj: dict[str, Any], key: str) -> bool:
    v = obj.get(key)
    if not isinstance(v, bool):
        raise MalformedMessage(f"{key}: expected true/false (got {_short(v)})")
    return v


def decode_state(payload: bytes) -> StateMsg:
    return state_from(load(payload, "state"))


def state_from(obj: dict[str, Any]) -> StateMsg:
    """The state in a loaded (``load``) message object."""
    seq = obj.get("seq")
    if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0:
        raise MalformedMessage(f"seq: expected a non-negative integer (got {_short(seq)})")
    t = _num(obj, "t")
    q = _vec3(obj, "q")
    v = _vec3(obj, "v")
    assert t is not None and q is not None and v is not None
    return StateMsg(
        vehicle_id=_str(obj, "id"),
        seq=seq,
        t_s=t,
        q_m=q,
        v_m_s=v,
        phase=_str(obj, "phase"),
        healthy=_bool(obj, "healthy"),
        escape_active=_bool(obj, "esc"),
        escape_axis=_vec3(obj, "axis", optional=True),
        a_m_s2=_vec3(obj, "a", optional=True),
        q_ref_m=_vec3(obj, "qr", optional=True),
        v_ref_m_s=_vec3(obj, "vr", optional=True),
        ref_ahead_s=_bounded(obj, "ra", 0.0, MAX_REF_AHEAD_S),
        in_slot=_bool(obj, "in_slot") if "in_slot" in obj else False,
    )


def decode_status(payload: bytes) -> StatusMsg:
    return status_from(load(payload, "status"))


def status_from(obj: dict[str, Any]) -> StatusMsg:
    """The status in a loaded (``load``) message object."""
    detail = obj.get("detail", "")
    if not isinstance(detail, str):
        raise MalformedMessage(f"detail: expected a string (got {_short(detail)})")
    return StatusMsg(
        vehicle_id=_str(obj, "id"),
        online=_bool(obj, "online"),
        phase=_str(obj, "phase"),
        t_s=_num(obj, "t", optional=True),
        detail=detail[:200],
        in_slot=_bool(obj, "in_slot") if "in_slot" in obj else False,
        obstructed=_bool(obj, "obstructed") if "obstructed" in obj else False,
        digest=_digest(obj),
        healthy=_bool(obj, "healthy") if "healthy" in obj else False,
        q_m=_vec3(obj, "q", optional=True),
        clocks=_clocks(obj),
        delay_s=_bounded(obj, "dly", 0.0, MAX_DELAY_S),
    )


def _clocks(obj: dict[str, Any]) -> tuple[tuple[str, float], ...]:
    """A status's clock report (absent: an older sender, or nothing heard yet)."""
    clk = obj.get("clk")
    if clk is None:
        return ()
    if not isinstance(clk, dict) or len(clk) > MAX_CLOCKS:
        raise MalformedMessage(
            f"clk: expected an object of at most {MAX_CLOCKS} vehicles (got {_short(clk)})"
        )
    out = []
    for vid, off in clk.items():
        if len(vid) > 64 or not _finite(off) or abs(off) > MAX_CLOCK_S:
            raise MalformedMessage(
                f"clk: expected vehicle ids to offsets within {MAX_CLOCK_S:g} s "
                f"(got {_short(vid)}: {_short(off)})"
            )
        out.append((vid, float(off)))
    return tuple(out)


def _bounded(obj: dict[str, Any], key: str, lo: float, hi: float) -> float:
    """An optional number within [lo, hi] [s] (absent: lo)."""
    x = _num(obj, key, optional=True)
    if x is None:
        return lo
    if not lo <= x <= hi:
        raise MalformedMessage(f"{key}: expected {lo:g}..{hi:g} s (got {x!r})")
    return x


_DIGEST = re.compile(r"[0-9a-f]{16}")


def _digest(obj: dict[str, Any]) -> str:
    """A status's mission digest: 16 lowercase hex digits, or "" (absent: an older sender)."""
    d = obj.get("digest", "")
    if not isinstance(d, str) or (d and _DIGEST.fullmatch(d) is None):
        raise MalformedMessage(f"digest: expected 16 hex digits (got {_short(d)})")
    return d


def decode_command(payload: bytes) -> CommandMsg:
    return command_from(load(payload, "cmd"))


def command_from(obj: dict[str, Any]) -> CommandMsg:
    """The command in a loaded (``load``) message object."""
    cmd = obj.get("cmd")
    if cmd not in COMMANDS:
        raise MalformedMessage(f"cmd: expected one of {', '.join(COMMANDS)} (got {_short(cmd)})")
    to = _str(obj, "to") if obj.get("to") is not None else None
    return CommandMsg(cmd, _str(obj, "from"), _num(obj, "t", optional=True), vehicle=to)
