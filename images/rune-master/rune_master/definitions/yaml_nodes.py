"""YAML with line numbers: compose the node tree, construct plain data, map error paths to lines.

pydantic reports a bad value by its path (``('robots', 2, 'radius')``) and knows nothing of
lines. Loading through ``yaml.compose`` keeps every node's start mark, so a path can be walked
back through the node tree to the line and column of the offending value — the Kathará-style
``file:line:col: robots[2].radius: …`` message. Duplicate mapping keys, which PyYAML silently
lets the last one win, are reported here too.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import yaml

from rune_master.definitions.errors import DefinitionError, Position, Problem
from rune_master.definitions.files import MAX_INPUT_BYTES, too_large, utf8_size

#: Deepest nesting accepted; the composer recurses per level and would overflow the stack.
MAX_DEPTH = 64
#: Most values a document may stand for, each alias counted as the values it repeats: the
#: anchors and aliases of a "billion laughs" text of a few hundred bytes expand to millions.
MAX_VALUES = 200_000
#: libyaml's parser and composer when PyYAML has them (4-8× faster than the pure-Python ones).
_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def _check_depth(text: str, file: str, loader: type = _LOADER) -> None:
    depth = 0
    for event in yaml.parse(text, Loader=loader):
        if isinstance(event, yaml.CollectionStartEvent):
            depth += 1
            if depth > MAX_DEPTH:
                mark = event.start_mark
                raise DefinitionError.at(file, mark.line + 1, mark.column + 1,
                                         f"YAML: nested deeper than {MAX_DEPTH} levels")
        elif isinstance(event, yaml.CollectionEndEvent):
            depth -= 1


def _children(node: yaml.Node) -> list[yaml.Node]:
    if isinstance(node, yaml.MappingNode):
        return [n for pair in node.value for n in pair]
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    return []


def _check_aliases(root: yaml.Node, file: str) -> None:
    """No value contains itself (``&e {x: *e}``), and the tree, aliases expanded, stays within
    :data:`MAX_VALUES`; linear in the text, since each node is sized once."""
    size: dict[int, int] = {}
    open_nodes: set[int] = set()
    stack: list[tuple[yaml.Node, bool]] = [(root, False)]
    while stack:
        node, done = stack.pop()
        key = id(node)
        if done:
            open_nodes.discard(key)
            size[key] = 1 + sum(size[id(c)] for c in _children(node))
            if size[key] > MAX_VALUES:
                where = position(file, node)
                raise DefinitionError.at(where.file, where.line, where.col,
                                         f"YAML: aliases expand this to more than "
                                         f"{MAX_VALUES:,} values")
            continue
        if key in size:
            continue
        open_nodes.add(key)
        stack.append((node, True))
        for child in _children(node):
            if id(child) in open_nodes:  # an alias is its anchor's node: point there
                where = position(file, child)
                raise DefinitionError.at(where.file, where.line, where.col,
                                         "YAML: recursive alias: this anchored value contains "
                                         "an alias of itself")
            if id(child) not in size:
                stack.append((child, False))


def compose(text: str, file: str) -> yaml.Node | None:
    """The node tree of a one-document YAML text; syntax errors, texts over
    :data:`~.files.MAX_INPUT_BYTES`, nesting over :data:`MAX_DEPTH` and aliases over
    :data:`MAX_VALUES` become DefinitionError."""
    if len(text) > MAX_INPUT_BYTES // 4 and (n := utf8_size(text)) > MAX_INPUT_BYTES:
        raise DefinitionError.at(file, 1, 1, too_large(n, "the text"))
    try:
        try:
            _check_depth(text, file)
        except yaml.MarkedYAMLError as exc:
            if "nesting depth" not in str(exc.problem):
                raise
            # libyaml reads a flow collection ahead and stops at its own limit of 1000 levels;
            # the pure-Python parser goes event by event, so it finds where level 65 opens
            _check_depth(text, file, yaml.SafeLoader)
            raise
        root = yaml.compose(text, Loader=_LOADER)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        line, col = (mark.line + 1, mark.column + 1) if mark else (1, 1)
        raise DefinitionError.at(file, line, col, f"YAML: {exc.problem or exc}") from exc
    except yaml.YAMLError as exc:
        raise DefinitionError.at(file, 1, 1, f"YAML: {exc}") from exc
    if root is not None:
        _check_aliases(root, file)
    return root


def construct(node: yaml.Node, file: str) -> Any:
    """Plain Python data (dicts, lists, scalars) from a node tree."""
    loader = yaml.SafeLoader("")
    try:
        return loader.construct_document(node)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or node.start_mark
        line, col = mark.line + 1, mark.column + 1
        raise DefinitionError.at(file, line, col, f"YAML: {exc.problem}") from exc
    except RecursionError as exc:
        raise DefinitionError.at(file, 1, 1, "YAML: nested too deeply") from exc
    finally:
        loader.dispose()


def position(file: str, node: yaml.Node) -> Position:
    return Position(file, node.start_mark.line + 1, node.start_mark.column + 1)


def duplicate_keys(node: yaml.Node, file: str) -> list[Problem]:
    """A problem for every key that appears twice in one mapping, anywhere in the tree."""
    problems: list[Problem] = []
    stack = [node]
    while stack:
        current = stack.pop()
        if isinstance(current, yaml.MappingNode):
            seen: dict[Any, Position] = {}
            for key, value in current.value:
                if isinstance(key, yaml.ScalarNode):
                    where = position(file, key)
                    if key.value in seen:
                        problems.append(Problem(where, f"duplicate key {key.value!r} "
                                                       f"(first at line {seen[key.value].line})"))
                    seen.setdefault(key.value, where)
                stack.append(value)
        elif isinstance(current, yaml.SequenceNode):
            stack.extend(current.value)
    return problems


def _child(node: yaml.Node, step: str | int) -> tuple[yaml.Node, yaml.Node] | None:
    """(key node, value node) of one step; for a sequence index the key is the item itself."""
    if isinstance(node, yaml.MappingNode) and isinstance(step, str):
        for key, value in node.value:
            if isinstance(key, yaml.ScalarNode) and key.value == step:
                return key, value
    if isinstance(node, yaml.SequenceNode) and isinstance(step, int):
        return (node.value[step],) * 2 if 0 <= step < len(node.value) else None
    return None


def locate(
    root: yaml.Node, loc: Sequence[str | int], skip: Iterable[str] = (), *, key: bool = False
) -> tuple[yaml.Node, str]:
    """The deepest node on path ``loc`` and the path as text (``robots[2].radius``).

    With ``key``, the node is the last step's key rather than its value (for an unknown key).
    Steps named in ``skip`` (union tags pydantic inserts) are left out when they are not keys.
    When the path leaves the tree (a missing field), the node is the last one found and the
    rest of the path is still spelled out.
    """
    skipped = set(skip)
    node, found, parts = root, True, []
    for i, step in enumerate(loc):
        child = _child(node, step) if found else None
        if child is None and step in skipped:
            continue
        if child is None:
            found = False
        else:
            node = child[0] if key and i == len(loc) - 1 else child[1]
        parts.append(f"[{step}]" if isinstance(step, int) else f".{step}")
    return node, "".join(parts).lstrip(".")
