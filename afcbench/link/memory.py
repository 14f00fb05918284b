"""An in-process link: both ends in one process, joined by a :class:`MemoryWire`.

For unit tests and for the lockstep mode. Messages still travel as JSON payloads through
the same decode-and-validate path as the zenoh backend, so the contract is identical;
delivery is synchronous (the receiving end's slot is filled inside ``publish_*``).
"""

from __future__ import annotations

import threading
from typing import Any

from afcbench import messages
from afcbench.errors import TransportError
from afcbench.keys import Key
from afcbench.link.base import ControllerLink, PlantLink, _LinkBase
from afcbench.messages import PlantCommand, PlantState

__all__ = ["MemoryControllerLink", "MemoryPlantLink", "MemoryWire", "memory_pair"]


class MemoryWire:
    """Joins at most one :class:`MemoryPlantLink` and one :class:`MemoryControllerLink`."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._receivers: dict[Key, _LinkBase[Any, Any]] = {}

    def _attach(self, key: Key, link: _LinkBase[Any, Any]) -> None:
        with self._lock:
            if key in self._receivers:
                raise TransportError(f"this MemoryWire already has a receiver of {key.value}")
            self._receivers[key] = link

    def _detach(self, key: Key, link: _LinkBase[Any, Any]) -> None:
        with self._lock:
            if self._receivers.get(key) is link:
                del self._receivers[key]

    def has_receiver(self, key: Key) -> bool:
        with self._lock:
            return key in self._receivers

    def inject(self, key: Key, payload: bytes | str) -> None:
        """Deliver a raw payload on ``key`` as if a remote process had put it (for tests)."""
        with self._lock:
            receiver = self._receivers.get(key)
        if receiver is not None:
            receiver._receive_payload(payload)


class MemoryPlantLink(PlantLink):
    """The emulator's end of a :class:`MemoryWire`."""

    def __init__(self, wire: MemoryWire) -> None:
        super().__init__()
        self._wire = wire
        wire._attach(Key.COMMAND, self)

    def _transmit(self, message: PlantState) -> None:
        self._wire.inject(Key.STATE, messages.encode(message))

    def _shutdown(self) -> None:
        self._wire._detach(Key.COMMAND, self)

    @property
    def peer_present(self) -> bool:
        return self._wire.has_receiver(Key.STATE)


class MemoryControllerLink(ControllerLink):
    """The controller's end of a :class:`MemoryWire`."""

    def __init__(self, wire: MemoryWire) -> None:
        super().__init__()
        self._wire = wire
        wire._attach(Key.STATE, self)

    def _transmit(self, message: PlantCommand) -> None:
        self._wire.inject(Key.COMMAND, messages.encode(message))

    def _shutdown(self) -> None:
        self._wire._detach(Key.STATE, self)

    @property
    def peer_present(self) -> bool:
        return self._wire.has_receiver(Key.COMMAND)


def memory_pair() -> tuple[MemoryPlantLink, MemoryControllerLink, MemoryWire]:
    """Two joined ends and their wire."""
    wire = MemoryWire()
    return MemoryPlantLink(wire), MemoryControllerLink(wire), wire
