"""Trigger expressions of the recorder (``afcbench record --trigger``).

A small grammar over the numeric fields of the recorded topics, parsed here by a
recursive-descent parser (never ``eval``)::

    expression := term ("or" term)*
    term       := factor ("and" factor)*
    factor     := "not" factor | "(" expression ")" | comparison
    comparison := operand OP operand          OP: <  <=  >  >=  ==  !=
    operand    := NUMBER | field | "abs" "(" field ")"
    field      := [TOPIC ":"] NAME            e.g. error, controller/telemetry:error

``TOPIC`` is a key name with or without its leading slash (``plant/state``,
``/plant/state``). A field without a topic must belong to exactly one topic
(``error`` is the telemetry's; ``friction_level`` is in ``plant/state`` and
``plant/friction``, so it needs its topic). Booleans compare as 0/1. At least one side
of each comparison is a field.

Fields hold their latest value (sample and hold): the expression is evaluated after
every message of a topic it names, with the newest value of every field it uses. A
field not seen yet (or null, as a ``controller/params`` field a put left out) makes its
comparison *unknown*; ``and``/``or``/``not`` follow three-valued logic (``unknown and
false`` is false, ``unknown or true`` is true, ``not unknown`` is unknown) and only a
true expression is an event.
"""

from __future__ import annotations

import math
import operator
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import msgspec

from afcbench.errors import AfcbenchError
from afcbench.messages import MESSAGE_OF_KEY

__all__ = ["Trigger", "TriggerError", "parse_trigger", "numeric_fields"]


class TriggerError(AfcbenchError, ValueError):
    """A trigger expression cannot be parsed or names an unknown field."""


_COMPARATORS: dict[str, Callable[[float, float], bool]] = {
    "<": operator.lt,
    "<=": operator.le,
    ">": operator.gt,
    ">=": operator.ge,
    "==": operator.eq,
    "!=": operator.ne,
}
_KEYWORDS = frozenset({"and", "or", "not", "abs"})
_TOKEN = re.compile(
    r"""
    (?P<space>\s+)
  | (?P<number>[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)
  | (?P<field>(?:/?[A-Za-z_]\w*(?:/[A-Za-z_]\w*)*:)?[A-Za-z_]\w*)
  | (?P<op><=|>=|==|!=|<|>)
  | (?P<paren>[()])
    """,
    re.VERBOSE,
)


def numeric_fields() -> dict[str, tuple[str, ...]]:
    """Topic -> the fields (wire names) of its message that hold a number or a boolean."""
    result: dict[str, tuple[str, ...]] = {}
    for key, cls in MESSAGE_OF_KEY.items():
        names = []
        for info in msgspec.structs.fields(cls):
            if _is_numeric(info.type):
                names.append(info.encode_name)
        result[key.topic] = tuple(names)
    return result


def _is_numeric(annotation: Any) -> bool:
    if annotation in (int, float, bool):
        return True
    args = getattr(annotation, "__args__", None)
    if args:
        present = [arg for arg in args if arg is not type(None)]
        return bool(present) and all(arg in (int, float, bool) for arg in present)
    return False


def _attribute_names() -> dict[str, dict[str, str]]:
    """Topic -> {wire name: attribute name} (``lambda`` is the attribute ``lambda_``)."""
    return {
        key.topic: {info.encode_name: info.name for info in msgspec.structs.fields(cls)}
        for key, cls in MESSAGE_OF_KEY.items()
    }


@dataclass(frozen=True)
class _Token:
    kind: str
    text: str
    column: int


@dataclass(frozen=True)
class _Field:
    topic: str
    name: str
    absolute: bool

    def describe(self) -> str:
        text = f"{self.topic[1:]}:{self.name}"
        return f"abs({text})" if self.absolute else text


@dataclass(frozen=True)
class _Compare:
    left: _Field | float
    op: str
    right: _Field | float


@dataclass(frozen=True)
class _Not:
    operand: _Node


@dataclass(frozen=True)
class _All:
    operands: tuple[_Node, ...]


@dataclass(frozen=True)
class _Any:
    operands: tuple[_Node, ...]


_Node = _Compare | _Not | _All | _Any


def _tokenize(text: str) -> list[_Token]:
    tokens: list[_Token] = []
    position = 0
    while position < len(text):
        match = _TOKEN.match(text, position)
        if match is None:
            raise TriggerError(
                f"trigger {text!r}: unexpected {text[position]!r} at column {position + 1}"
            )
        kind = match.lastgroup or ""
        if kind != "space":
            tokens.append(_Token(kind, match.group(), position + 1))
        position = match.end()
    return tokens


class _Parser:
    def __init__(self, text: str) -> None:
        self.text = text
        self.tokens = _tokenize(text)
        self.index = 0
        self.fields = numeric_fields()
        self.topic_of_field: dict[str, list[str]] = {}
        for topic, names in self.fields.items():
            for name in names:
                self.topic_of_field.setdefault(name, []).append(topic)

    # -- helpers ------------------------------------------------------------------

    def fail(self, message: str, token: _Token | None = None) -> TriggerError:
        where = f" at column {token.column}" if token is not None else " at the end of the expression"
        return TriggerError(f"trigger {self.text!r}: {message}{where}")

    def peek(self) -> _Token | None:
        return self.tokens[self.index] if self.index < len(self.tokens) else None

    def take(self) -> _Token:
        token = self.peek()
        if token is None:
            raise self.fail("something is missing")
        self.index += 1
        return token

    def keyword(self, word: str) -> bool:
        token = self.peek()
        if token is not None and token.kind == "field" and token.text == word:
            self.index += 1
            return True
        return False

    def expect_paren(self, paren: str) -> None:
        token = self.peek()
        if token is None or token.text != paren:
            raise self.fail(f"expected {paren!r}", token)
        self.index += 1

    # -- grammar --------------------------------------------------------------------

    def parse(self) -> _Node:
        if not self.tokens:
            raise TriggerError("trigger expression is empty")
        node = self.expression()
        token = self.peek()
        if token is not None:
            raise self.fail(f"unexpected {token.text!r}", token)
        return node

    def expression(self) -> _Node:
        operands = [self.term()]
        while self.keyword("or"):
            operands.append(self.term())
        return operands[0] if len(operands) == 1 else _Any(tuple(operands))

    def term(self) -> _Node:
        operands = [self.factor()]
        while self.keyword("and"):
            operands.append(self.factor())
        return operands[0] if len(operands) == 1 else _All(tuple(operands))

    def factor(self) -> _Node:
        if self.keyword("not"):
            return _Not(self.factor())
        token = self.peek()
        if token is not None and token.text == "(":
            self.index += 1
            node = self.expression()
            self.expect_paren(")")
            return node
        return self.comparison()

    def comparison(self) -> _Compare:
        left = self.operand()
        token = self.peek()
        if token is None or token.kind != "op":
            raise self.fail("expected a comparison (<, <=, >, >=, ==, !=)", token)
        self.index += 1
        right = self.operand()
        if not isinstance(left, _Field) and not isinstance(right, _Field):
            raise self.fail("a comparison needs a field on one side", token)
        return _Compare(left, token.text, right)

    def operand(self) -> _Field | float:
        token = self.take()
        if token.kind == "number":
            return float(token.text)
        if token.kind != "field":
            raise self.fail(f"expected a number or a field, got {token.text!r}", token)
        if token.text == "abs":
            self.expect_paren("(")
            inner = self.take()
            if inner.kind != "field" or inner.text in _KEYWORDS:
                raise self.fail("abs() takes a field", inner)
            field = self.field(inner, absolute=True)
            self.expect_paren(")")
            return field
        if token.text in _KEYWORDS:
            raise self.fail(f"expected a number or a field, got {token.text!r}", token)
        return self.field(token, absolute=False)

    def field(self, token: _Token, *, absolute: bool) -> _Field:
        topic_text, colon, name = token.text.rpartition(":")
        if colon:
            topic = "/" + topic_text.lstrip("/")
            if topic not in self.fields:
                known = ", ".join(t[1:] for t in self.fields)
                raise self.fail(f"unknown topic {topic_text!r} (one of {known})", token)
            if name not in self.fields[topic]:
                numeric = ", ".join(self.fields[topic])
                raise self.fail(f"{topic[1:]} has no numeric field {name!r} (it has {numeric})", token)
            return _Field(topic, name, absolute)
        topics = self.topic_of_field.get(name, [])
        if not topics:
            raise self.fail(f"no topic has a numeric field {name!r}", token)
        if len(topics) > 1:
            options = " or ".join(f"{t[1:]}:{name}" for t in topics)
            raise self.fail(f"field {name!r} is in several topics: write {options}", token)
        return _Field(topics[0], name, absolute)


def _fields_of(node: _Node) -> list[_Field]:
    if isinstance(node, _Compare):
        return [side for side in (node.left, node.right) if isinstance(side, _Field)]
    if isinstance(node, _Not):
        return _fields_of(node.operand)
    return [field for operand in node.operands for field in _fields_of(operand)]


class Trigger:
    """A parsed trigger: feed it every message with :meth:`observe`."""

    def __init__(self, text: str) -> None:
        self.text = text
        self._root = _Parser(text).parse()
        fields = _fields_of(self._root)
        attributes = _attribute_names()
        # topic -> (wire name, attribute name) of the fields used from it
        self._watch: dict[str, tuple[tuple[str, str], ...]] = {}
        for field in fields:
            pair = (field.name, attributes[field.topic][field.name])
            if pair not in self._watch.get(field.topic, ()):
                self._watch[field.topic] = (*self._watch.get(field.topic, ()), pair)
        self._values: dict[tuple[str, str], float | None] = {}

    @property
    def topics(self) -> frozenset[str]:
        """The topics whose messages can change the expression's value."""
        return frozenset(self._watch)

    def observe(self, topic: str, message: msgspec.Struct) -> bool:
        """Take the fields of ``message`` (on ``topic``) and return the expression's value;
        False for a topic the expression does not name."""
        watched = self._watch.get(topic)
        if watched is None:
            return False
        for name, attribute in watched:
            value = getattr(message, attribute, None)
            self._values[(topic, name)] = None if value is None else float(value)
        return self._evaluate(self._root) is True

    def _value(self, side: _Field | float) -> float | None:
        if not isinstance(side, _Field):
            return side
        value = self._values.get((side.topic, side.name))
        if value is None or math.isnan(value):
            return None
        return abs(value) if side.absolute else value

    def _evaluate(self, node: _Node) -> bool | None:
        """Kleene's three-valued logic: None is "unknown" (a field not seen yet)."""
        if isinstance(node, _Compare):
            left, right = self._value(node.left), self._value(node.right)
            if left is None or right is None:
                return None
            return _COMPARATORS[node.op](left, right)
        if isinstance(node, _Not):
            value = self._evaluate(node.operand)
            return None if value is None else not value
        values = [self._evaluate(operand) for operand in node.operands]
        if isinstance(node, _All):
            if False in values:
                return False
            return None if None in values else True
        if True in values:
            return True
        return None if None in values else False

    def __repr__(self) -> str:
        return f"Trigger({self.text!r})"


def parse_trigger(text: str) -> Trigger:
    """Parse ``text``; raise :class:`TriggerError` (one line naming the problem) if it is bad."""
    return Trigger(text)

