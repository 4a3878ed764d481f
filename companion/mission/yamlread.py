"""Read a mission file's YAML as hostile input: bounded size, depth and node count, no aliases.

A mission file may come from anyone, so the reader refuses what YAML allows but a mission never
needs, before it can cost time or memory:

- files larger than ``MAX_FILE_BYTES`` (checked before reading, and again on what was read);
- aliases (``*name``): an alias bomb grows 9x per level, and missions have no use for them;
- nesting deeper than ``MAX_DEPTH`` (the composer would otherwise recurse until RecursionError);
- more than ``MAX_NODES`` scalars, sequences and mappings in the document;
- a key given twice in one mapping (YAML says keys are unique; PyYAML keeps the last silently);
- integers longer than ``MAX_INT_DIGITS`` digits (CPython refuses to convert long ones anyway).

Every refusal is a ``YamlRefused`` carrying a one-line reason with the line and column.
Parsing uses libyaml's event parser when it is built in (five times faster than pure Python)
and PyYAML's own composer, extended with the limits above.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from yaml.composer import Composer
from yaml.constructor import SafeConstructor
from yaml.events import AliasEvent, MappingStartEvent, ScalarEvent, SequenceStartEvent
from yaml.nodes import MappingNode, Node
from yaml.resolver import Resolver

MAX_FILE_BYTES = 1 << 20  # 1 MiB; the missions in missions/ are about 2 KB
MAX_DEPTH = 64  # a mission nests about 5 levels
MAX_NODES = 100_000  # 1000 obstacles are about 5000 nodes
MAX_INT_DIGITS = 100

try:  # libyaml's event parser, or PyYAML's pure-Python one
    from yaml._yaml import CParser as _Parser

    _C_PARSER = True
except ImportError:  # pragma: no cover - depends on how PyYAML was built
    from yaml.parser import Parser as _Parser

    _C_PARSER = False


class YamlRefused(ValueError):
    """The YAML text is refused; ``str(exc)`` is one line naming where and why."""


def _where(mark: Any) -> str:
    return f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""


class _BoundedComposer(Composer):  # type: ignore[misc]
    """PyYAML's composer with a depth limit, a node budget and aliases refused."""

    def __init__(self) -> None:
        super().__init__()
        self._depth = 0
        self._nodes = 0

    def compose_node(self, parent: Node | None, index: Any) -> Node | None:
        event = self.peek_event()
        if isinstance(event, AliasEvent):
            raise YamlRefused(
                f"{_where(event.start_mark)}YAML aliases (*{event.anchor}) are not allowed in "
                "mission files (write the value out)"
            )
        if isinstance(event, ScalarEvent | SequenceStartEvent | MappingStartEvent):
            self._nodes += 1
            if self._nodes > MAX_NODES:
                raise YamlRefused(
                    f"{_where(event.start_mark)}expected at most {MAX_NODES} YAML values in a "
                    "mission file"
                )
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH:
                raise YamlRefused(
                    f"{_where(event.start_mark)}expected at most {MAX_DEPTH} levels of nesting"
                )
            return super().compose_node(parent, index)  # type: ignore[no-any-return, unused-ignore]
        finally:
            self._depth -= 1


class _StrictConstructor(SafeConstructor):  # type: ignore[misc]
    """PyYAML's safe constructor, refusing duplicate keys and huge integers."""

    def construct_mapping(self, node: Node, deep: bool = False) -> dict[Any, Any]:
        if isinstance(node, MappingNode):
            seen: set[Any] = set()
            for key_node, _ in node.value:
                key = self.construct_object(key_node, deep=True)
                try:
                    duplicate = key in seen
                    seen.add(key)
                except TypeError:  # an unhashable key: the base class says so with a mark
                    continue
                if duplicate:
                    raise YamlRefused(
                        f"{_where(key_node.start_mark)}duplicate key {_short_key(key)} "
                        "(expected each key once per mapping)"
                    )
        return super().construct_mapping(node, deep=deep)  # type: ignore[no-any-return]

    def construct_yaml_int(self, node: Node) -> int:
        digits = sum(ch.isdigit() for ch in str(node.value))
        if digits > MAX_INT_DIGITS:
            raise YamlRefused(
                f"{_where(node.start_mark)}integer with {digits} digits "
                f"(expected at most {MAX_INT_DIGITS})"
            )
        return super().construct_yaml_int(node)  # type: ignore[no-any-return]


_StrictConstructor.add_constructor("tag:yaml.org,2002:int", _StrictConstructor.construct_yaml_int)


def _short_key(key: Any) -> str:
    text = repr(key) if isinstance(key, str | int | float | bool) else type(key).__name__
    return text if len(text) <= 40 else text[:37] + "..."


class _Loader(_BoundedComposer, _Parser, _StrictConstructor, Resolver):  # type: ignore[misc]
    def __init__(self, text: str) -> None:
        _Parser.__init__(self, text)
        _BoundedComposer.__init__(self)
        _StrictConstructor.__init__(self)
        Resolver.__init__(self)


def read_text(path: Path) -> str:
    """The file's text, refusing files over MAX_FILE_BYTES without reading them whole.

    Raises OSError / UnicodeDecodeError as ``open`` does, YamlRefused when too large.
    """
    with path.open("rb") as f:
        data = f.read(MAX_FILE_BYTES + 1)
    if len(data) > MAX_FILE_BYTES:
        raise YamlRefused(
            f"file larger than {MAX_FILE_BYTES // 1024} KiB (expected a mission file)"
        )
    return data.decode("utf-8")


def compose(text: str) -> Node | None:
    """The text's single YAML document as a node tree (None when empty), within the limits.

    Raises YamlRefused, or yaml.YAMLError for a syntax error.
    """
    loader = _Loader(text)
    try:
        node: Node | None = loader.get_single_node()
        return node
    finally:
        loader.dispose()


def construct(node: Node | None) -> Any:
    """Python values (dict, list, str, int, float, bool, None...) from a composed node."""
    if node is None:
        return None
    loader = _Loader("")
    try:
        return loader.construct_document(node)
    finally:
        loader.dispose()


__all__ = ["MAX_DEPTH", "MAX_FILE_BYTES", "MAX_NODES", "YamlRefused", "compose", "construct"]
