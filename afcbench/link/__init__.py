"""The transport between the plant emulator and the controller (see :mod:`afcbench.link.base`).

Backends: ``memory`` (in-process, :mod:`afcbench.link.memory`) and ``zenoh``
(:mod:`afcbench.link.zenoh`); the zenoh names are imported lazily so that code using
only the memory backend does not load zenoh.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from afcbench.link.base import ControllerLink, LinkCounters, PlantLink, RejectionCounter
from afcbench.link.memory import MemoryControllerLink, MemoryPlantLink, MemoryWire, memory_pair

if TYPE_CHECKING:
    from afcbench.link.zenoh import (
        SUPERVISORY_KEYS,
        SupervisoryChannel,
        ZenohControllerLink,
        ZenohPlantLink,
        declare_alive,
        list_alive,
        publish_time_ns,
    )

__all__ = [
    "ControllerLink",
    "LinkCounters",
    "MemoryControllerLink",
    "MemoryPlantLink",
    "MemoryWire",
    "PlantLink",
    "RejectionCounter",
    "SUPERVISORY_KEYS",
    "SupervisoryChannel",
    "ZenohControllerLink",
    "ZenohPlantLink",
    "declare_alive",
    "list_alive",
    "memory_pair",
    "publish_time_ns",
]

_ZENOH_NAMES = frozenset(
    {
        "SUPERVISORY_KEYS",
        "SupervisoryChannel",
        "ZenohControllerLink",
        "ZenohPlantLink",
        "declare_alive",
        "list_alive",
        "publish_time_ns",
    }
)


def __getattr__(name: str) -> Any:
    if name in _ZENOH_NAMES:
        return getattr(importlib.import_module("afcbench.link.zenoh"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
