"""Load and validate mission files: YAML in, a frozen Mission or one MissionError out."""

from __future__ import annotations

import math
import re
import reprlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ValidationError

from companion.errors import MissionError
from companion.mission.obstacles import GenerationError, generate_balls
from companion.mission.schema import Mission
from companion.mission.yamlread import YamlRefused, compose, construct, read_text

MAX_PROBLEMS = 20  # lines reported per file; the rest are counted


def load_mission(path: str | Path) -> Mission:
    """Read, parse and validate a mission file; raise MissionError listing every problem.

    The file is hostile input (see companion.mission.yamlread for the YAML limits): whatever it
    holds, the answer is a Mission or a MissionError, quickly.
    """
    source = str(path)
    try:
        text = read_text(Path(path))
    except FileNotFoundError:
        raise MissionError(
            source, ["file not found (expected a readable mission YAML file)"]
        ) from None
    except IsADirectoryError:
        raise MissionError(source, ["is a directory (expected a mission YAML file)"]) from None
    except YamlRefused as exc:
        raise MissionError(source, [str(exc)]) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise MissionError(source, [f"cannot read file: {_short_text(str(exc))}"]) from None
    try:
        root = compose(text)
        data = construct(root)
    except YamlRefused as exc:
        raise MissionError(source, [str(exc)]) from None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        what = exc.problem or exc.context or "syntax error"
        what = what.removeprefix("did not find ")  # libyaml's wording -> PyYAML's
        raise MissionError(source, [f"{where}YAML syntax error: {_short_text(what)}"]) from None
    except yaml.YAMLError as exc:
        raise MissionError(source, [f"YAML error: {_short_text(str(exc))}"]) from None
    except (ValueError, OverflowError) as exc:  # e.g. a timestamp with month 13
        raise MissionError(source, [f"bad YAML value: {_short_text(str(exc))}"]) from None
    try:
        return parse_mission(data, source=source)
    except MissionError as exc:
        raise MissionError(source, _bounded(_with_lines(root, exc.problems))) from None


def _bounded(problems: list[str]) -> list[str]:
    if len(problems) <= MAX_PROBLEMS:
        return problems
    rest = len(problems) - MAX_PROBLEMS
    return [*problems[:MAX_PROBLEMS], f"... and {rest} more problems"]


_PATH_PART = re.compile(r"([^.\[\]]+)|\[(\d+)\]")
_PLAIN_KEY = re.compile(r"[A-Za-z0-9_-]{1,40}")


def _with_lines(root: yaml.Node | None, problems: list[str]) -> list[str]:
    """Append ' (line N)' to each problem whose field path is found in the YAML node tree."""
    out = []
    for problem in problems:
        path = problem.split(": ", 1)[0]
        line = _line_of(root, path) if " " not in path else None
        out.append(f"{problem} (line {line})" if line is not None else problem)
    return out


def _line_of(node: yaml.Node | None, path: str) -> int | None:
    """1-based line of the node at ``path`` ('vehicles[2].start_m'), or of its deepest parent."""
    if node is None:
        return None
    found = node
    for name, index in _PATH_PART.findall(path):
        child: yaml.Node | None = None
        if name and isinstance(found, yaml.MappingNode):
            child = next((v for k, v in found.value if getattr(k, "value", None) == name), None)
            if child is None:  # an unknown or missing key: point at the key itself if present
                key = next((k for k, _ in found.value if getattr(k, "value", None) == name), None)
                return int((key or found).start_mark.line) + 1
        elif index and isinstance(found, yaml.SequenceNode) and int(index) < len(found.value):
            child = found.value[int(index)]
        if child is None:
            break
        found = child
    return int(found.start_mark.line) + 1


def parse_mission(data: Any, *, source: str = "<mission>") -> Mission:
    """Validate an already parsed mapping (e.g. built by a benchmark) into a Mission."""
    if not isinstance(data, Mapping):
        got = "an empty file" if data is None else type(data).__name__
        raise MissionError(
            source, [f"expected a mapping of mission fields at the top level (got {got})"]
        )
    try:
        mission = Mission.model_validate(data)
    except ValidationError as exc:
        raise MissionError(source, _pydantic_problems(exc)) from None
    problems = cross_check(mission)
    if problems:
        raise MissionError(source, problems)
    explicit = mission.obstacles.balls
    balls = explicit
    if mission.obstacles.random is not None:
        keep = [v.start_m for v in mission.vehicles] + [mission.target_m]
        try:
            balls = explicit + generate_balls(mission.obstacles.random, keep, explicit)
        except GenerationError as exc:
            raise MissionError(source, [f"obstacles.random: {exc}"]) from None
    mission._balls = balls
    return mission


def _pydantic_problems(exc: ValidationError) -> list[str]:
    """One line per error, without length complaints caused by items that failed themselves."""
    errors = exc.errors()
    locs = [tuple(e.get("loc", ())) for e in errors]
    keep = []
    for e, loc in zip(errors, locs, strict=True):
        if e.get("type") == "too_short" and any(
            other[: len(loc)] == loc and len(other) > len(loc) for other in locs
        ):
            continue
        keep.append(format_error(e))
    return keep


def loc_path(loc: Sequence[int | str]) -> str:
    """('vehicles', 2, 'start_m') -> 'vehicles[2].start_m'."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            name = str(part)
            if not _PLAIN_KEY.fullmatch(name):  # a hostile key: quoted, one line, short
                name = _short(name)
            out += ("." if out else "") + name
    return out or "(top level)"


def _model_at(loc: Sequence[int | str]) -> type[BaseModel] | None:
    """The pydantic model class that holds the field at ``loc`` (for listing allowed keys)."""
    model: Any = Mission
    for part in loc[:-1]:
        if isinstance(part, int):
            continue
        if not (isinstance(model, type) and issubclass(model, BaseModel)):
            return None
        field = model.model_fields.get(str(part))
        if field is None:
            return None
        model = _first_model(field.annotation)
    return model if isinstance(model, type) and issubclass(model, BaseModel) else None


def _first_model(annotation: Any) -> Any:
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in getattr(annotation, "__args__", ()) or ():
        found = _first_model(arg)
        if found is not None:
            return found
    return None


_REPR = reprlib.Repr()
_REPR.maxlevel = 2
_REPR.maxstring = _REPR.maxother = _REPR.maxlong = 40
_REPR.maxlist = _REPR.maxtuple = _REPR.maxdict = _REPR.maxset = 4


def _short(value: Any) -> str:
    """A bad value for an error line: shortened before it is rendered, never more than 60 chars.

    reprlib stops at depth 2 and a few items, so a huge or deeply nested value costs nothing.
    """
    try:
        text = _REPR.repr(value)
    except (ValueError, RecursionError):  # e.g. an int too long for str()
        text = f"<{type(value).__name__}>"
    return _short_text(text)


def _short_text(text: str) -> str:
    """One line of at most 60 characters."""
    text = " ".join(text.split())
    return text if len(text) <= 60 else text[:57] + "..."


def format_error(err: Mapping[str, Any]) -> str:
    """One pydantic error -> 'field.path: expected ... (got ...)'."""
    loc = tuple(err.get("loc", ()))
    path = loc_path(loc)
    kind = err.get("type", "")
    msg = str(err.get("msg", ""))
    if kind == "missing":
        return f"{path}: required field is missing"
    if kind == "extra_forbidden":
        model = _model_at(loc)
        allowed = f" (expected one of: {', '.join(model.model_fields)})" if model else ""
        return f"{path}: unknown field{allowed}"
    if kind == "tuple_type":  # YAML has lists, not tuples
        msg = "expected a list"
    elif kind == "too_long":  # without the input: it may be a huge list
        ctx = err.get("ctx", {})
        return f"{path}: expected at most {ctx.get('max_length')} items"
    elif kind == "finite_number":
        msg = "expected a finite number"
    elif kind in ("model_type", "model_attributes_type", "dict_type"):  # not pydantic's class
        msg = "expected a mapping"
    elif msg.startswith("Input should be "):
        msg = "expected " + msg[len("Input should be ") :]
    elif msg.startswith("Value error, "):
        msg = msg[len("Value error, ") :]
    elif msg.startswith("String should match pattern "):
        msg = "expected a string matching " + msg[len("String should match pattern ") :]
    if kind == "literal_error" or "input" not in err:
        return f"{path}: {msg}"
    return f"{path}: {msg} (got {_short(err['input'])})"


def _inside(p: Sequence[float], lo: Sequence[float], hi: Sequence[float]) -> bool:
    return all(a <= x <= b for x, a, b in zip(p, lo, hi, strict=True))


def _slot_spacing(m: Mission) -> list[str]:
    """Slots (the leader's at the origin) must be at least min_separation_m apart."""
    from companion.core.formation import slot_offset

    pts: list[tuple[str, list[float], str]] = [(m.leader, [0.0, 0.0, 0.0], "leader")]
    for k, s in enumerate(m.formation.slots):
        pts.append((s.vehicle, [float(x) for x in slot_offset(s)], f"formation.slots[{k}]"))
    out = []
    sep = m.limits.min_separation_m
    for a in range(len(pts)):
        for b in range(a + 1, len(pts)):
            d = math.dist(pts[a][1], pts[b][1])
            if d < max(sep, 1e-6):
                out.append(
                    f"{pts[b][2]}: expected slots at least limits.min_separation_m = {sep} m "
                    f"apart ({pts[a][0]} and {pts[b][0]} are {d:.2f} m apart)"
                )
    return out


def cross_check(m: Mission) -> list[str]:
    """Checks that span several fields; each problem names the field it is about."""
    problems: list[str] = []
    ids = [v.id for v in m.vehicles]
    seen: set[str] = set()
    for i, vid in enumerate(ids):
        if vid in seen:
            problems.append(f"vehicles[{i}].id: expected a unique id (got duplicate {vid!r})")
        seen.add(vid)
    idset = set(ids)
    if m.leader not in idset:
        problems.append(f"leader: expected the id of one of the vehicles {ids} (got {m.leader!r})")
    for i, v in enumerate(m.vehicles):
        if v.start_m[2] <= 0:
            problems.append(
                f"vehicles[{i}].start_m: expected a start altitude z > 0 [m] (got {v.start_m[2]})"
            )
    r_v = m.limits.vehicle_radius_m
    for i, v in enumerate(m.vehicles):
        for j, b in enumerate(m.obstacles.balls):
            if math.dist(v.start_m, b.center_m) <= b.radius_m + r_v:
                problems.append(
                    f"vehicles[{i}].start_m: expected a start outside every obstacle "
                    f"(inside obstacles.balls[{j}])"
                )
    for j, b in enumerate(m.obstacles.balls):
        if math.dist(m.target_m, b.center_m) <= b.radius_m + r_v:
            problems.append(
                f"target_m: expected a target outside every obstacle (inside obstacles.balls[{j}])"
            )
    # formation slots
    followers = [vid for vid in ids if vid != m.leader]
    slotted: set[str] = set()
    for k, s in enumerate(m.formation.slots):
        where = f"formation.slots[{k}].vehicle"
        if s.vehicle not in idset:
            problems.append(f"{where}: expected the id of a vehicle (got {s.vehicle!r})")
        elif s.vehicle == m.leader:
            problems.append(
                f"{where}: expected a follower, the leader has no slot (got {s.vehicle!r})"
            )
        elif s.vehicle in slotted:
            problems.append(
                f"{where}: expected one slot per follower (got a second for {s.vehicle!r})"
            )
        slotted.add(s.vehicle)
    if m.leader in idset:
        for vid in followers:
            if vid not in slotted:
                problems.append(
                    f"formation.slots: expected a slot for follower {vid!r} (none given)"
                )
    if m.target_m[2] <= 0:
        problems.append(f"target_m: expected a target altitude z > 0 [m] (got {m.target_m[2]})")
    if m.leader in idset and not problems:
        problems += _slot_spacing(m)
    if m.formation.heading == "start_to_target" and m.formation.heading_deg is not None:
        problems.append(
            "formation.heading_deg: only used with heading: fixed (heading is start_to_target)"
        )
    if m.formation.heading == "fixed" and m.formation.heading_deg is None:
        problems.append("formation.heading_deg: expected a heading [deg] when heading is 'fixed'")
    if m.formation.heading == "start_to_target" and m.leader in idset:
        start = m.vehicles[ids.index(m.leader)].start_m
        if math.dist(start[:2], m.target_m[:2]) < 1e-6:
            problems.append(
                "formation.heading: start_to_target needs a target horizontally away from the "
                "leader's start (use heading: fixed)"
            )
    # graph
    adj: dict[str, set[str]] = {vid: set() for vid in ids}
    if m.graph.kind == "explicit":
        for k, (ea, eb) in enumerate(m.graph.edges):
            for end, name in ((0, ea), (1, eb)):
                if name not in idset:
                    problems.append(
                        f"graph.edges[{k}][{end}]: expected a vehicle id (got {name!r})"
                    )
            if ea == eb:
                problems.append(
                    f"graph.edges[{k}]: expected two different vehicles (got {ea!r} twice)"
                )
            if ea in adj and eb in adj:
                adj[ea].add(eb)
                adj[eb].add(ea)
        if m.leader in idset:
            for vid in followers:
                if m.leader not in adj[vid]:
                    problems.append(
                        f"graph.edges: expected follower {vid!r} to be adjacent to the leader "
                        f"{m.leader!r} (no edge)"
                    )
    elif m.graph.edges:
        problems.append(
            f"graph.edges: only allowed with kind 'explicit' (kind is {m.graph.kind!r})"
        )
    # geofence
    fence = m.limits.geofence
    if fence is not None:
        if not all(a < b for a, b in zip(fence.min_m, fence.max_m, strict=True)):
            problems.append("limits.geofence: expected min_m < max_m on every axis")
        else:
            if not _inside(m.target_m, fence.min_m, fence.max_m):
                problems.append(
                    f"target_m: expected a target inside limits.geofence (got {list(m.target_m)})"
                )
            for i, v in enumerate(m.vehicles):
                if not _inside(v.start_m, fence.min_m, fence.max_m):
                    problems.append(
                        f"vehicles[{i}].start_m: expected a start inside limits.geofence"
                    )
    rnd = m.obstacles.random
    if rnd is not None:
        if not all(a <= b for a, b in zip(rnd.region_min_m, rnd.region_max_m, strict=True)):
            problems.append("obstacles.random.region_max_m: expected >= region_min_m on every axis")
        if rnd.radius_range_m[0] > rnd.radius_range_m[1]:
            problems.append("obstacles.random.radius_range_m: expected [min, max] with min <= max")
    if m.escape.release_cos > m.escape.oppose_cos:
        problems.append(
            f"escape.release_cos: expected <= escape.oppose_cos = {m.escape.oppose_cos} "
            f"(hysteresis; got {m.escape.release_cos})"
        )
    return problems
