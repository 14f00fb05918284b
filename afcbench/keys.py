"""The Zenoh key space of a bench (SPEC §4): ``afc/<bench>/<name>``."""

from __future__ import annotations

import re
from enum import Enum

__all__ = ["DEFAULT_BENCH", "Key", "key_expr", "topic_of", "validate_bench_id", "alive_key"]

DEFAULT_BENCH = "bench0"
PREFIX = "afc"

_BENCH_RE = re.compile(r"^[A-Za-z0-9_\-]+$")


class Key(str, Enum):
    """Every key of a bench, relative to its prefix."""

    STATE = "plant/state"
    COMMAND = "plant/command"
    FRICTION = "plant/friction"
    TELEMETRY = "controller/telemetry"
    PARAMS = "controller/params"
    REFERENCE = "reference"
    STATS = "bench/stats"

    @property
    def topic(self) -> str:
        """The MCAP topic of this key (SPEC §6): a leading slash, no prefix."""
        return "/" + self.value


def validate_bench_id(bench: str) -> str:
    """Return ``bench`` if it is a usable bench id, else raise ``ValueError``."""
    if not _BENCH_RE.match(bench):
        raise ValueError(
            f"bench id {bench!r} is not valid: use letters, digits, '-' and '_' only"
        )
    return bench


def key_expr(bench: str, key: Key | str) -> str:
    """The full key expression of ``key`` on bench ``bench``."""
    name = key.value if isinstance(key, Key) else key
    return f"{PREFIX}/{validate_bench_id(bench)}/{name}"


def alive_key(bench: str, role: str) -> str:
    """The liveliness token key of ``role`` on ``bench``."""
    return key_expr(bench, f"alive/{role}")


def topic_of(key: Key | str) -> str:
    """The MCAP topic for a key name (``plant/state`` -> ``/plant/state``)."""
    name = key.value if isinstance(key, Key) else key
    return "/" + name
