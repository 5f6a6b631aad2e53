"""RUNE definition files: parse, expand the compact forms, resolve modules → ExperimentDefinition.

Parse raw, then resolve: :mod:`.rune_syntax` checks the shape of the text; this
module gives the arguments their meaning and checks references:

* ``SPACE(rb[001-100], local, robot.so.1)`` — a *range* ``[lo-hi]`` in a name stands for
  ``rb001`` … ``rb100`` (zero-padded to the width of ``lo`` when ``lo`` has a leading zero). A host
  may hold a range of the same length (``172.16.3.[2-101]``): the i-th space gets the i-th host.
* ``CONDUIT(rb*, map_manager)`` — an endpoint may be a glob pattern (``*``, ``?``, ``[abc]``)
  over the spaces defined, or a range; the conduit stands for every ordered pair of the two
  sides, minus pairs from a space to itself. A pattern that matches nothing is an error, and so
  is a name or range naming a space that no SPACE defines.
* ``MODULE(my_robot.so.*, robot, my/robot:1.0)`` in a ``BGNMODULELIST`` section adds a module
  pattern to the registry for this file (see :mod:`.modules`).

Every problem is collected with its file, line and column, then raised in one
:class:`~rune_master.definitions.errors.DefinitionError`. Sizes are capped (:data:`MAX_SPACES`)
so that no input, however odd, can make the parser run out of memory.
"""

from __future__ import annotations

import difflib
import re
from collections.abc import Collection
from fnmatch import fnmatchcase
from pathlib import Path

import numpy as np

from rune_master.definitions.definition import Conduits, ExperimentDefinition, Space
from rune_master.definitions.errors import DefinitionError, Position, Problem
from rune_master.definitions.files import read_input
from rune_master.definitions.modules import ModuleRegistry, UnknownModuleError, default_registry
from rune_master.definitions.rune_syntax import Arg, RawDefinition, Section, Statement, parse_raw

#: The most spaces one file may define (the thesis ran 111).
MAX_SPACES = 1024
#: The most names the SPACE statements may expand to, repeats counted (every name costs work
#: even when it is a duplicate).
MAX_NAMED = 4 * MAX_SPACES
#: How many problems get a "did you mean" (each compares a name with every space).
HINTS = 20
#: The most different patterns among the CONDUIT endpoints: each is matched against every
#: space (a name or a range is looked up, so there may be any number of those).
MAX_PATTERNS = 256

NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_.-]{0,62}")
HOST = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.:-]{0,252}")
_RANGE = re.compile(r"\[(\d+)-(\d+)\]")
_NAME_RULE = "a letter or '_', then letters, digits, '_', '.' or '-' (at most 63)"


def expand_range(text: str) -> list[str]:
    """``rb[01-03]`` → ``['rb01', 'rb02', 'rb03']``; text without a range → ``[text]``.

    Raises ValueError (the message says what is wrong) for several ranges, a reversed range, or
    more than :data:`MAX_SPACES` names.
    """
    found = list(_RANGE.finditer(text))
    if not found:
        return [text]
    if len(found) > 1:
        raise ValueError(f"{text!r} has {len(found)} ranges; at most one [lo-hi] is allowed")
    m = found[0]
    lo_text, hi_text = m.group(1), m.group(2)
    lo, hi = int(lo_text), int(hi_text)
    if hi < lo:
        raise ValueError(f"range [{lo_text}-{hi_text}] in {text!r} runs backwards")
    if hi - lo + 1 > MAX_SPACES:
        raise ValueError(f"range [{lo_text}-{hi_text}] has {hi - lo + 1} names; "
                         f"at most {MAX_SPACES} spaces are allowed")
    width = len(lo_text) if lo_text.startswith("0") and len(lo_text) > 1 else 0
    head, tail = text[: m.start()], text[m.end():]
    return [f"{head}{n:0{width}d}{tail}" for n in range(lo, hi + 1)]


def is_pattern(text: str) -> bool:
    """True for a glob pattern (``*``, ``?``, or a ``[...]`` that is not a ``[lo-hi]`` range)."""
    if "*" in text or "?" in text:
        return True
    return "[" in text and _RANGE.search(text) is None


def parse_definition(
    text: str, file: str = "<string>", registry: ModuleRegistry | None = None
) -> ExperimentDefinition:
    """Parse and resolve a RUNE file's text; raises DefinitionError listing every problem."""
    return resolve(parse_raw(text, file), registry or default_registry())


def load_definition(
    path: str | Path, registry: ModuleRegistry | None = None
) -> ExperimentDefinition:
    """Read and parse a RUNE file; an unreadable file is a DefinitionError too."""
    return parse_definition(read_input(path, "RUNE file"), str(path), registry)


def resolve(raw: RawDefinition, registry: ModuleRegistry) -> ExperimentDefinition:
    """Give a parsed file its meaning: modules, expanded spaces, expanded conduits."""
    problems: list[Problem] = []
    registry = registry.copy()
    if "MODULE" in raw.sections:
        _register_modules(raw.sections["MODULE"], registry, problems)
    spaces = _spaces(raw.sections["SPACE"], registry, problems)
    conduits = _conduits(raw.sections["CONDUIT"], spaces, problems)
    if problems:
        raise DefinitionError(problems)
    return ExperimentDefinition(tuple(spaces.values()), conduits, raw.file)


def _register_modules(section: Section, registry: ModuleRegistry, problems: list[Problem]) -> None:
    for st in section.statements:
        pattern, kind, image = (a.text for a in st.args)
        try:
            registry.register(pattern, kind, image)
        except ValueError as exc:
            text = str(exc)
            arg = st.args[1] if "kind" in text else st.args[2] if "image" in text else st.args[0]
            problems.append(Problem(arg.where, text))


def _spaces(
    section: Section, registry: ModuleRegistry, problems: list[Problem]
) -> dict[str, Space]:
    spaces: dict[str, Space] = {}
    named = 0  # names the statements expand to, repeats counted: each costs work
    for st in section.statements:
        named += _range_size(st.args[0].text)
        if named > MAX_NAMED:
            problems.append(Problem(st.where, f"the SPACE statements name more than "
                                              f"{MAX_NAMED:,} spaces, repeats counted"))
            return spaces
        repeated: list[Space] = []
        for space in _expand_space(st, registry, problems):
            if space.name in spaces:
                repeated.append(spaces[space.name])
                continue
            if len(spaces) == MAX_SPACES:
                problems.append(Problem(st.where, f"more than {MAX_SPACES} spaces"))
                return spaces
            spaces[space.name] = space
        if repeated:  # one problem per statement, not one per name of its range
            first = repeated[0]
            what = (f"space {first.name!r} (" if len(repeated) == 1 else
                    f"spaces {first.name!r} … {repeated[-1].name!r} ({len(repeated)} names; ")
            problems.append(Problem(st.args[0].where, f"duplicate {what}first defined at "
                                                      f"{first.where})"))
    return spaces


def _range_size(text: str) -> int:
    """How many names ``text`` expands to (1 for a bad range: its error comes later)."""
    found = _RANGE.search(text)
    if found is None:
        return 1
    return max(1, int(found.group(2)) - int(found.group(1)) + 1)


def _expand_space(st: Statement, registry: ModuleRegistry, problems: list[Problem]) -> list[Space]:
    name_arg, host_arg, module_arg = st.args
    before = len(problems)
    names = _expanded(name_arg, problems) or []
    hosts = _expanded(host_arg, problems) or []
    if len(hosts) > 1 and len(hosts) != len(names):
        problems.append(Problem(host_arg.where, f"host range gives {len(hosts)} hosts for "
                                                f"{len(names)} space name(s); they must match"))
    for name in names[:1]:
        if not NAME.fullmatch(name):
            problems.append(
                Problem(name_arg.where, f"bad space name {name!r}: expected {_NAME_RULE}"))
    for host in hosts[:1]:
        if not HOST.fullmatch(host):
            problems.append(Problem(host_arg.where, f"bad host {host!r}: expected 'local', "
                                                    "an address or a host name"))
    try:
        binding = registry.resolve(module_arg.text)
    except UnknownModuleError as exc:
        problems.append(Problem(module_arg.where, str(exc)))
    if len(problems) > before:
        # Still define the names (with no kind), so conduits naming them do not cascade errors.
        return [Space(n, host_arg.text, module_arg.text, "", "", name_arg.where) for n in names]
    if len(hosts) == 1:
        hosts = hosts * len(names)
    return [Space(n, h, module_arg.text, binding.kind, binding.image, name_arg.where,
                  host_arg.where)
            for n, h in zip(names, hosts, strict=True)]


def _expanded(arg: Arg, problems: list[Problem]) -> list[str] | None:
    try:
        return expand_range(arg.text)
    except ValueError as exc:
        problems.append(Problem(arg.where, str(exc)))
        return None


def _conduits(
    section: Section, spaces: dict[str, Space], problems: list[Problem]
) -> Conduits:
    names = list(spaces)
    index = {n: i for i, n in enumerate(names)}
    matrix = np.zeros((len(names), len(names)), dtype=bool)
    literal: dict[tuple[str, str], Position] = {}
    endpoints = _Endpoints(spaces, problems)
    for st in section.statements:
        src, dst = (endpoints.select(arg) for arg in st.args)
        if src is None or dst is None:
            continue
        key = (st.args[0].text, st.args[1].text)
        if len(src) == len(dst) == 1 and not any(is_pattern(t) for t in key):
            if key in literal:
                problems.append(Problem(st.where, f"duplicate conduit ({key[0]}, {key[1]}) "
                                                  f"(first at {literal[key]})"))
                continue
            literal[key] = st.where
            if src == dst:
                problems.append(Problem(st.where, f"conduit from {src[0]!r} to itself"))
                continue
        rows = np.fromiter((index[a] for a in src), dtype=np.intp, count=len(src))
        cols = np.fromiter((index[b] for b in dst), dtype=np.intp, count=len(dst))
        if len(src) * len(dst) == len(set(src) & set(dst)) == 1:
            problems.append(Problem(st.where, "conduit gives no pair of distinct spaces"))
        matrix[np.ix_(rows, cols)] = True
    np.fill_diagonal(matrix, False)  # a pattern on both sides stands for no self conduits
    return Conduits(names, matrix)


class _Endpoints:
    """CONDUIT endpoints resolved to space names, each text once (a file may repeat one
    thousands of times), with at most :data:`MAX_PATTERNS` different patterns."""

    def __init__(self, spaces: dict[str, Space], problems: list[Problem]) -> None:
        self.spaces, self.problems = spaces, problems
        self.selected: dict[str, list[str] | None] = {}
        self.patterns = 0

    def select(self, arg: Arg) -> list[str] | None:
        """The names ``arg`` stands for, or None after reporting a problem."""
        if arg.text in self.selected:
            return self.selected[arg.text]
        found: list[str] | None = None
        if is_pattern(arg.text) and self.patterns == MAX_PATTERNS:
            self.problems.append(Problem(arg.where, f"more than {MAX_PATTERNS} different "
                                         "CONDUIT patterns; each is matched against every "
                                         "space"))
        else:
            self.patterns += is_pattern(arg.text)
            try:  # a close name is looked for among all the spaces: for the first problems only
                found = select_spaces(arg.text, self.spaces,
                                      hint=len(self.problems) < HINTS)
            except ValueError as exc:
                self.problems.append(Problem(arg.where, str(exc)))
        self.selected[arg.text] = found
        return found


def select_spaces(text: str, names: Collection[str], hint: bool = True) -> list[str]:
    """The names ``text`` stands for among ``names``: a glob pattern, a ``[lo-hi]`` range or
    one name (a CONDUIT endpoint, a fault's target); ValueError saying what is wrong (with a
    close name as a hint, unless not ``hint``)."""
    if is_pattern(text):
        matched = [n for n in names if fnmatchcase(n, text)]
        if not matched:
            raise ValueError(f"pattern {text!r} matches no space")
        return matched
    expanded = expand_range(text)
    missing = [n for n in expanded if n not in names]
    if missing:
        raise ValueError(_unknown(missing, text, names if hint else ()))
    return expanded


def _unknown(missing: list[str], text: str, spaces: Collection[str]) -> str:
    if missing[0] != text:
        more = f" and {len(missing) - 1} more" if len(missing) > 1 else ""
        return f"unknown space {missing[0]!r}{more} (from range {text!r}); no SPACE defines it"
    close = difflib.get_close_matches(text, list(spaces), n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    return f"unknown space {text!r}: no SPACE defines it{hint}"
