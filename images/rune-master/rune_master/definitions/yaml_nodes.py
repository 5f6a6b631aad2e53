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

#: Deepest nesting accepted; PyYAML's composer recurses per level and would overflow the stack.
MAX_DEPTH = 64


def _check_depth(text: str, file: str) -> None:
    depth = 0
    for event in yaml.parse(text, Loader=yaml.SafeLoader):
        if isinstance(event, yaml.CollectionStartEvent):
            depth += 1
            if depth > MAX_DEPTH:
                mark = event.start_mark
                raise DefinitionError.at(file, mark.line + 1, mark.column + 1,
                                         f"YAML: nested deeper than {MAX_DEPTH} levels")
        elif isinstance(event, yaml.CollectionEndEvent):
            depth -= 1


def compose(text: str, file: str) -> yaml.Node | None:
    """The node tree of a one-document YAML text; syntax errors become DefinitionError."""
    try:
        _check_depth(text, file)
        return yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        line, col = (mark.line + 1, mark.column + 1) if mark else (1, 1)
        raise DefinitionError.at(file, line, col, f"YAML: {exc.problem or exc}") from exc
    except yaml.YAMLError as exc:
        raise DefinitionError.at(file, 1, 1, f"YAML: {exc}") from exc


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
