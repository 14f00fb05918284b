"""The transport interface between the plant emulator and the controller.

One interface, several backends (python-can's ``BusABC``): :class:`PlantLink` is the
emulator's end, :class:`ControllerLink` the controller's. The base classes do the
parts every backend shares, once:

- **latest wins** on receive: a newer message replaces an older unread one (counted in
  ``replaced``); a loop always acts on the newest state / command, never on a backlog;
- **validation**: every received payload goes through :func:`afcbench.messages.decode`;
  a bad one is counted in ``rejected[kind]``, logged once per kind and never returned;
- timeouts, closing, counters.

A backend implements only :meth:`_LinkBase._transmit` (send one message) and calls
one of the receive hooks from wherever its data arrives (a zenoh callback, a CAN
reader thread, the other end of an in-process pair):

- :meth:`_LinkBase._receive_payload` for JSON bytes (zenoh, memory);
- :meth:`_LinkBase._receive_fields` for a mapping of field values (CAN signals decoded
  by the DBC), which is validated by exactly the same code path;
- :meth:`_LinkBase._reject` for a backend-level fault (a frame with a wrong length).
"""

from __future__ import annotations

import logging
import math
import threading
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType, TracebackType
from typing import Any, ClassVar, Generic, Self, TypeVar

import msgspec

from afcbench import messages
from afcbench.errors import MessageError, TransportError
from afcbench.messages import PlantCommand, PlantState

__all__ = ["ControllerLink", "LinkCounters", "PlantLink", "RejectionCounter"]

_log = logging.getLogger(__name__)

_Tx = TypeVar("_Tx", PlantState, PlantCommand)
_Rx = TypeVar("_Rx", PlantState, PlantCommand)
_M = TypeVar("_M")


@dataclass(frozen=True, slots=True)
class LinkCounters:
    """A snapshot of a link's counters."""

    sent: int = 0
    received: int = 0
    """valid messages received (including those later replaced)"""
    replaced: int = 0
    """valid messages overwritten by a newer one before being polled (latest-wins drops)"""
    rejected: Mapping[str, int] = field(default_factory=dict)
    """invalid payloads by ``MessageError.kind``"""

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())


class RejectionCounter:
    """Counts rejected payloads by kind and logs the first of each kind (thread-safe)."""

    def __init__(self, *, logger: logging.Logger, what: str) -> None:
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}
        self._logger = logger
        self._what = what

    def add(self, kind: str, detail: str) -> None:
        with self._lock:
            count = self._counts.get(kind, 0) + 1
            self._counts[kind] = count
        if count == 1:
            self._logger.warning(
                "%s: rejected a payload (%s): %s; further %r rejections are counted silently",
                self._what,
                kind,
                detail,
                kind,
            )

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())


class _LatestSlot(Generic[_M]):
    """One message, overwritten by newer ones; an Event wakes a waiting reader."""

    __slots__ = ("_lock", "_event", "_value", "received", "replaced", "closed")

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._event = threading.Event()
        self._value: _M | None = None
        self.received = 0
        self.replaced = 0
        self.closed = False

    def offer(self, value: _M) -> None:
        with self._lock:
            if self._value is not None:
                self.replaced += 1
            self._value = value
            self.received += 1
            self._event.set()

    def take(self, timeout_s: float | None) -> _M | None:
        if timeout_s is None or timeout_s > 0.0:
            self._event.wait(timeout_s)
        with self._lock:
            if self.closed:
                raise TransportError("the link is closed")
            value, self._value = self._value, None
            self._event.clear()
            return value

    def close(self) -> None:
        with self._lock:
            self.closed = True
            self._event.set()


class _LinkBase(ABC, Generic[_Tx, _Rx]):
    """What both ends of a link share; see the module docstring."""

    _receives: ClassVar[type[msgspec.Struct]]
    _sends: ClassVar[type[msgspec.Struct]]

    def __init__(self) -> None:
        self._slot: _LatestSlot[_Rx] = _LatestSlot()
        self._rejections = RejectionCounter(logger=_log, what=f"{type(self).__name__} <- {self._receives.__name__}")
        self._sent = 0
        self._listener: Callable[[Any], None] | None = None
        self._closed = False
        self._close_lock = threading.Lock()

    # -- the backend's part ------------------------------------------------------------

    @abstractmethod
    def _transmit(self, message: _Tx) -> None:
        """Send ``message`` to the other end (never blocks for long)."""

    def _shutdown(self) -> None:
        """Release the backend's resources (publishers, subscribers, buses); called once."""

    @property
    def peer_present(self) -> bool:
        """True when the backend knows a receiver is attached (always True if it cannot tell)."""
        return True

    # -- receive hooks, callable from any thread ----------------------------------------

    def _receive_payload(self, payload: bytes | bytearray | memoryview | str) -> None:
        """Decode and validate a JSON payload; store it (latest wins) or count it rejected."""
        try:
            message = messages.decode(self._receives, payload)
        except MessageError as err:
            self._rejections.add(err.kind, str(err))
            return
        listener = self._listener
        if listener is not None:
            self._slot.received += 1
            listener(message)
            return
        self._slot.offer(message)

    def _receive_fields(self, fields: Mapping[str, Any]) -> None:
        """Validate field values (e.g. CAN signals) by the same path as a JSON payload."""
        for name, value in fields.items():
            if isinstance(value, float) and not math.isfinite(value):
                self._rejections.add("not-finite", f"{self._receives.__name__}.{name} is not finite")
                return
        try:
            payload = msgspec.json.encode(fields)
        except (TypeError, msgspec.EncodeError) as err:
            self._rejections.add("fields", f"{self._receives.__name__}: cannot encode fields ({err})")
            return
        self._receive_payload(payload)

    def _reject(self, kind: str, detail: str) -> None:
        """Count a payload the backend itself found unusable."""
        self._rejections.add(kind, detail)

    def set_listener(self, listener: Callable[[_Rx], None] | None) -> None:
        """Hand each valid message to ``listener`` on the receiving thread, instead of
        keeping it for :meth:`poll` (``None``: back to polling).

        A reactive loop answers from the transport's own thread and saves a thread
        hand-off per message; the listener must be quick and must not raise.
        """
        self._listener = listener

    # -- the template methods the public API calls --------------------------------------

    def _publish(self, message: _Tx) -> None:
        if self._closed:
            raise TransportError(f"{type(self).__name__} is closed")
        if not isinstance(message, self._sends):
            raise TypeError(f"expected {self._sends.__name__}, got {type(message).__name__}")
        self._transmit(message)
        self._sent += 1

    def _poll(self, timeout_s: float | None) -> _Rx | None:
        if timeout_s is not None and not timeout_s >= 0.0:
            raise ValueError(f"timeout_s must be >= 0 or None, got {timeout_s!r}")
        return self._slot.take(timeout_s)

    # -- counters and lifetime ------------------------------------------------------------

    @property
    def rejected(self) -> Mapping[str, int]:
        """Invalid payloads received, by kind (a read-only snapshot)."""
        return MappingProxyType(self._rejections.snapshot())

    @property
    def replaced(self) -> int:
        """Valid messages dropped because a newer one arrived before the poll."""
        return self._slot.replaced

    def counters(self) -> LinkCounters:
        """A snapshot of every counter."""
        return LinkCounters(
            sent=self._sent,
            received=self._slot.received,
            replaced=self._slot.replaced,
            rejected=self._rejections.snapshot(),
        )

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Stop sending and receiving; wake (with TransportError) a poll in progress. Idempotent."""
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
        try:
            self._shutdown()
        finally:
            self._slot.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


class PlantLink(_LinkBase[PlantState, PlantCommand]):
    """The emulator's end: publishes ``plant/state``, receives ``plant/command``."""

    _sends = PlantState
    _receives = PlantCommand

    def publish_state(self, state: PlantState) -> None:
        """Send one state sample."""
        self._publish(state)

    def poll_command(self, timeout_s: float | None = 0.0) -> PlantCommand | None:
        """The newest unread command, waiting up to ``timeout_s`` (None: forever; 0: not at all).

        Returns None on timeout. Raises TransportError once the link is closed.
        """
        return self._poll(timeout_s)


class ControllerLink(_LinkBase[PlantCommand, PlantState]):
    """The controller's end: receives ``plant/state``, publishes ``plant/command``."""

    _sends = PlantCommand
    _receives = PlantState

    def publish_command(self, command: PlantCommand) -> None:
        """Send one command (``seq`` echoing the state it answers)."""
        self._publish(command)

    def poll_state(self, timeout_s: float | None = 0.0) -> PlantState | None:
        """The newest unread state, waiting up to ``timeout_s`` (None: forever; 0: not at all).

        Returns None on timeout. Raises TransportError once the link is closed.
        """
        return self._poll(timeout_s)
