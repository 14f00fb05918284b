"""TOML text from a scenario table (``tomllib`` only reads).

Writes what scenario files hold: strings, booleans, integers, floats, arrays (nested),
tables and arrays of tables (``[[runs]]``). ``tomllib.loads(dumps(table)) == table`` for
every such table; anything else (dates, None, other objects) is a ``TypeError``.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from typing import Any

__all__ = ["dumps"]

_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def _key(name: str) -> str:
    return name if _BARE_KEY.fullmatch(name) else f'"{_escaped(name)}"'


def _escaped(text: str) -> str:
    # JSON's escapes (\" \\ \n \t \uXXXX ...) are TOML's too; TOML also forbids a raw DEL.
    return json.dumps(text, ensure_ascii=False)[1:-1].replace("\x7f", "\\u007f")


def _string(text: str) -> str:
    """A basic string; a multi-line one (newlines kept) when ``text`` has newlines."""
    if "\n" in text:
        return '"""\n' + "\n".join(_escaped(line) for line in text.split("\n")) + '"""'
    return f'"{_escaped(text)}"'


def _value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return _string(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_value(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{_key(str(k))} = {_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(f"cannot write {type(value).__name__} {value!r} as TOML")


def _is_table_array(value: Any) -> bool:
    return isinstance(value, (list, tuple)) and bool(value) and all(isinstance(v, Mapping) for v in value)


def _table(table: Mapping[str, Any], path: tuple[str, ...], lines: list[str]) -> None:
    for name, value in table.items():
        if not isinstance(value, Mapping) and not _is_table_array(value):
            lines.append(f"{_key(str(name))} = {_value(value)}")
    for name, value in table.items():
        here = (*path, _key(str(name)))
        if isinstance(value, Mapping):
            lines.extend(["", f"[{'.'.join(here)}]"])
            _table(value, here, lines)
        elif _is_table_array(value):
            for entry in value:
                lines.extend(["", f"[[{'.'.join(here)}]]"])
                _table(entry, here, lines)


def dumps(table: Mapping[str, Any]) -> str:
    """``table`` as TOML text (top-level keys first, then tables, then arrays of tables)."""
    lines: list[str] = []
    _table(table, (), lines)
    return "\n".join(lines).lstrip("\n") + "\n"
