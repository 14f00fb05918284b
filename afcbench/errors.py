"""The exception tree of afcbench.

Every error a user can cause (a bad scenario, a malformed message, a broken recording)
is one of these, and each also subclasses the matching built-in so that callers that
only know ``ValueError`` or ``RuntimeError`` still catch it.
"""

from __future__ import annotations

__all__ = [
    "AfcbenchError",
    "ScenarioError",
    "MessageError",
    "TransportError",
    "RecordingError",
]


class AfcbenchError(Exception):
    """Base class of every afcbench error."""


class ScenarioError(AfcbenchError, ValueError):
    """A scenario file (or a ``--set`` override) is malformed; the message names the key."""


class MessageError(AfcbenchError, ValueError):
    """A payload that crossed a process boundary is malformed or out of range.

    ``kind`` is a short, stable label (``"json"``, ``"range"``, ...) used to count
    rejections and to log each kind of rejection once.
    """

    def __init__(self, message: str, *, kind: str = "invalid") -> None:
        super().__init__(message)
        self.kind = kind


class TransportError(AfcbenchError, RuntimeError):
    """A link (Zenoh session, CAN bus) could not be opened or was lost."""


class RecordingError(AfcbenchError, RuntimeError):
    """An MCAP recording cannot be written or read."""
