"""Swarm bus messages and their versioned JSON encoding; decoding validates every field."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any, Literal

from companion.errors import MalformedMessage

VERSION = 1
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


def encode_state(m: StateMsg) -> bytes:
    return json.dumps(
        {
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
        },
        separators=(",", ":"),
    ).encode()


def encode_status(m: StatusMsg) -> bytes:
    body = {"ver": VERSION, "kind": "status", "id": m.vehicle_id, "online": m.online}
    body.update({"phase": m.phase, "t": m.t_s, "detail": m.detail, "in_slot": m.in_slot})
    body["obstructed"] = m.obstructed
    return json.dumps(body, separators=(",", ":")).encode()


def encode_command(m: CommandMsg) -> bytes:
    body = {"ver": VERSION, "kind": "cmd", "cmd": m.command, "from": m.sender, "t": m.t_s}
    if m.vehicle is not None:
        body["to"] = m.vehicle
    return json.dumps(body, separators=(",", ":")).encode()


def _load(payload: bytes, kind: str) -> dict[str, Any]:
    try:
        obj = json.loads(payload)
    except (ValueError, UnicodeDecodeError) as exc:
        raise MalformedMessage(f"not JSON ({exc})") from None
    if not isinstance(obj, dict):
        raise MalformedMessage("expected a JSON object")
    if obj.get("ver") != VERSION:
        raise MalformedMessage(f"ver: expected {VERSION} (got {obj.get('ver')!r})")
    if obj.get("kind") != kind:
        raise MalformedMessage(f"kind: expected {kind!r} (got {obj.get('kind')!r})")
    return obj


def _num(obj: dict[str, Any], key: str, *, optional: bool = False) -> float | None:
    v = obj.get(key)
    if v is None and optional:
        return None
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise MalformedMessage(f"{key}: expected a finite number (got {v!r})")
    return float(v)


def _vec3(obj: dict[str, Any], key: str, *, optional: bool = False) -> Vec3 | None:
    v = obj.get(key)
    if v is None and optional:
        return None
    if not isinstance(v, list) or len(v) != 3:
        raise MalformedMessage(f"{key}: expected 3 numbers (got {v!r})")
    out = []
    for x in v:
        if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
            raise MalformedMessage(f"{key}: expected 3 finite numbers (got {v!r})")
        out.append(float(x))
    return (out[0], out[1], out[2])


def _str(obj: dict[str, Any], key: str) -> str:
    v = obj.get(key)
    if not isinstance(v, str) or len(v) > 64:
        raise MalformedMessage(f"{key}: expected a short string (got {v!r})")
    return v


def _bool(obj: dict[str, Any], key: str) -> bool:
    v = obj.get(key)
    if not isinstance(v, bool):
        raise MalformedMessage(f"{key}: expected true/false (got {v!r})")
    return v


def decode_state(payload: bytes) -> StateMsg:
    obj = _load(payload, "state")
    seq = obj.get("seq")
    if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0:
        raise MalformedMessage(f"seq: expected a non-negative integer (got {seq!r})")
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
    )


def decode_status(payload: bytes) -> StatusMsg:
    obj = _load(payload, "status")
    detail = obj.get("detail", "")
    if not isinstance(detail, str):
        raise MalformedMessage(f"detail: expected a string (got {detail!r})")
    return StatusMsg(
        vehicle_id=_str(obj, "id"),
        online=_bool(obj, "online"),
        phase=_str(obj, "phase"),
        t_s=_num(obj, "t", optional=True),
        detail=detail[:200],
        in_slot=_bool(obj, "in_slot") if "in_slot" in obj else False,
        obstructed=_bool(obj, "obstructed") if "obstructed" in obj else False,
    )


def decode_command(payload: bytes) -> CommandMsg:
    obj = _load(payload, "cmd")
    cmd = obj.get("cmd")
    if cmd not in COMMANDS:
        raise MalformedMessage(f"cmd: expected one of {', '.join(COMMANDS)} (got {cmd!r})")
    to = _str(obj, "to") if obj.get("to") is not None else None
    return CommandMsg(cmd, _str(obj, "from"), _num(obj, "t", optional=True), vehicle=to)
