"""Lexer and parser for RUNE experiment definition files: text → sections of raw statements.

The syntax is the one of the thesis' Appendix C, which must parse exactly as written::

    BGNSPACELIST
    SPACE(map_manager, 172.16.3.1, map_manager.so.1)
    SPACE(robot2, 172.16.3.3,robot.so.1)
    ENDSPACELIST
    BGNCONDUITLIST
    CONDUIT(robot2, map_manager)
    ENDCONDUITLIST

A file is a sequence of sections ``BGN<X>LIST … END<X>LIST`` (X = SPACE, CONDUIT or MODULE, each
at most once, in any order; SPACE and CONDUIT are required). Inside a section every statement is
``X(arg, arg, …)``. Whitespace and blank lines are free; ``#`` and ``//`` start a comment that
runs to the end of the line. An argument is any run of characters other than whitespace, ``(),``
and ``#`` — what it means (a name, a range, a pattern, a host) is decided by
:mod:`rune_master.definitions.rune`, not here.

This stage only checks the shape of the text. It keeps going after an error (skipping to the next
line) so that one run reports every problem, each with its file, line and column.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

from rune_master.definitions.errors import DefinitionError, Position, Problem

#: Statement keyword → the names of its arguments, in order.
STATEMENTS: dict[str, tuple[str, ...]] = {
    "SPACE": ("name", "host", "module"),
    "CONDUIT": ("from", "to"),
    "MODULE": ("pattern", "kind", "image"),
}
REQUIRED_SECTIONS = ("SPACE", "CONDUIT")
_PUNCT = "(),"


@dataclass(frozen=True, slots=True)
class Token:
    """``kind`` is ``word``, ``(``, ``)``, ``,`` or ``eof``; ``bol``: first token of its line."""

    kind: str
    text: str
    line: int
    col: int
    bol: bool


@dataclass(frozen=True, slots=True)
class Arg:
    text: str
    where: Position


@dataclass(frozen=True, slots=True)
class Statement:
    keyword: str
    args: tuple[Arg, ...]
    where: Position


@dataclass(frozen=True, slots=True)
class Section:
    keyword: str
    statements: tuple[Statement, ...]
    where: Position


@dataclass(frozen=True, slots=True)
class RawDefinition:
    """The sections of one file, keyed by statement keyword (``SPACE``, ``CONDUIT``, ``MODULE``)."""

    file: str
    sections: dict[str, Section]


def tokenize(text: str) -> Iterator[Token]:
    """Split ``text`` into tokens; always ends with one ``eof`` token."""
    line, col, i, bol = 1, 1, 0, True
    n = len(text)
    while i < n:
        ch = text[i]
        if ch == "\n":
            line, col, i, bol = line + 1, 1, i + 1, True
        elif ch.isspace():
            col, i = col + 1, i + 1
        elif ch == "#" or text.startswith("//", i):
            while i < n and text[i] != "\n":
                i += 1
                col += 1
        elif ch in _PUNCT:
            yield Token(ch, ch, line, col, bol)
            col, i, bol = col + 1, i + 1, False
        else:
            j = i
            while j < n and not (text[j].isspace() or text[j] in _PUNCT or text[j] == "#"):
                j += 1
            yield Token("word", text[i:j], line, col, bol)
            col, i, bol = col + (j - i), j, False
    yield Token("eof", "", line, col, True)


def _describe(token: Token) -> str:
    return "end of file" if token.kind == "eof" else repr(token.text)


class _Parser:
    def __init__(self, text: str, file: str) -> None:
        self.file = file
        self.tokens = list(tokenize(text))
        self.i = 0
        self.problems: list[Problem] = []

    @property
    def tok(self) -> Token:
        """The current token; past the end it stays the final ``eof``."""
        return self.tokens[min(self.i, len(self.tokens) - 1)]

    def pos(self, token: Token) -> Position:
        return Position(self.file, token.line, token.col)

    def error(self, token: Token, message: str) -> None:
        self.problems.append(Problem(self.pos(token), message))

    def skip_line(self) -> None:
        """Recover from an error: drop tokens up to the first one of a later line."""
        if self.tok.kind != "eof":
            self.i += 1
        while self.tok.kind != "eof" and not self.tok.bol:
            self.i += 1

    def parse(self) -> RawDefinition:
        sections: dict[str, Section] = {}
        expected = " or ".join(f"BGN{k}LIST" for k in STATEMENTS)
        while self.tok.kind != "eof":
            keyword = _section_keyword(self.tok, "BGN")
            if keyword is None:
                self.error(self.tok, f"expected {expected}, found {_describe(self.tok)}")
                self.skip_line()
                continue
            section = self.section(keyword)
            if keyword in sections:
                first = sections[keyword].where
                self.error_at(section.where, f"second {keyword} list (the first opens at {first})")
            else:
                sections[keyword] = section
        for keyword in REQUIRED_SECTIONS:
            if keyword not in sections:
                self.error(self.tok, f"missing BGN{keyword}LIST … END{keyword}LIST section")
        return RawDefinition(self.file, sections)

    def error_at(self, where: Position, message: str) -> None:
        self.problems.append(Problem(where, message))

    def section(self, keyword: str) -> Section:
        opening = self.tok
        self.i += 1
        statements: list[Statement] = []
        end = f"END{keyword}LIST"
        while True:
            tok = self.tok
            if tok.kind == "word" and tok.text == end:
                self.i += 1
                break
            if tok.kind == "eof":
                self.error(tok, f"expected {end} before end of file "
                                f"(BGN{keyword}LIST at {self.pos(opening)})")
                break
            if _section_keyword(tok, "BGN") is not None:
                self.error(tok, f"expected {end} before {tok.text} "
                                f"(BGN{keyword}LIST at {self.pos(opening)})")
                break
            if tok.kind == "word" and tok.text == keyword:
                statement = self.statement(keyword)
                if statement is not None:
                    statements.append(statement)
                continue
            self.error(tok, f"expected {keyword}(…) or {end}, found {_describe(tok)}")
            self.skip_line()
        if not statements and not self._has_error_since(opening):
            self.error(opening, f"empty {keyword} list: expected at least one {keyword}(…)")
        return Section(keyword, tuple(statements), self.pos(opening))

    def _has_error_since(self, token: Token) -> bool:
        return any((p.where.line, p.where.col) >= (token.line, token.col) for p in self.problems)

    def statement(self, keyword: str) -> Statement | None:
        head = self.tok
        self.i += 1
        if self.tok.kind != "(":
            self.error(self.tok, f"expected '(' after {keyword}, found {_describe(self.tok)}")
            self.skip_line()
            return None
        self.i += 1
        args: list[Arg] = []
        while True:
            tok = self.tok
            if tok.kind != "word":
                self.error(tok, f"expected {self._arg_name(keyword, len(args))}, "
                                f"found {_describe(tok)}")
                self.skip_line()
                return None
            args.append(Arg(tok.text, self.pos(tok)))
            self.i += 1
            sep = self.tok
            self.i += 1
            if sep.kind == ")":
                break
            if sep.kind != ",":
                self.i -= 1
                self.error(sep, f"expected ',' or ')', found {_describe(sep)}")
                self.skip_line()
                return None
        return self._checked(Statement(keyword, tuple(args), self.pos(head)))

    def _arg_name(self, keyword: str, index: int) -> str:
        names = STATEMENTS[keyword]
        return f"{keyword}'s {names[index]}" if index < len(names) else "')'"

    def _checked(self, statement: Statement) -> Statement | None:
        names = STATEMENTS[statement.keyword]
        if len(statement.args) == len(names):
            return statement
        self.error_at(statement.where, f"{statement.keyword} takes {len(names)} arguments "
                                       f"({', '.join(names)}), got {len(statement.args)}")
        return None


def _section_keyword(token: Token, prefix: str) -> str | None:
    if token.kind != "word":
        return None
    for keyword in STATEMENTS:
        if token.text == f"{prefix}{keyword}LIST":
            return keyword
    return None


def parse_raw(text: str, file: str = "<string>") -> RawDefinition:
    """Parse the shape of a RUNE file; raises :class:`DefinitionError` listing every problem."""
    parser = _Parser(text, file)
    raw = parser.parse()
    if parser.problems:
        raise DefinitionError(parser.problems)
    return raw
