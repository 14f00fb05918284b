"""Triggered recording: only the windows around trigger events reach the file, as a scope
keeps the samples around its trigger.

Every message goes through :class:`TriggeredSink`. While no window is open it waits in a
ring buffer holding the last ``pre`` seconds (by ``log_time``) of every topic. A message
for which the trigger is true is an *event*: the ring's messages from ``event - pre`` on
are written, then everything up to ``event + post``. An event inside an open window
extends it to its own ``event + post``, so overlapping windows merge into one and no
message is written twice.
"""

from __future__ import annotations

import json
import logging
from collections import deque
from typing import Protocol

import msgspec

from afcbench.recording.trigger import Trigger

__all__ = ["MessageSink", "TriggeredSink"]

logger = logging.getLogger(__name__)

NS_PER_S = 1_000_000_000
DEFAULT_RING_CAPACITY = 500_000
"""messages held for the pre-trigger window (about 2.5 minutes of a 1 kHz bench)"""
MAX_WINDOWS_LISTED = 10_000


class MessageSink(Protocol):
    """Where recorded messages go (a :class:`RecordingWriter` or a rotating set of files).
    ``topic`` is given for a message without a Zenoh key (``/can/frames``), else None."""

    def add(
        self,
        message: msgspec.Struct,
        *,
        log_time_ns: int,
        publish_time_ns: int | None = None,
        topic: str | None = None,
    ) -> None: ...


class TriggeredSink:
    """Pass to ``sink`` only the messages within ``pre`` / ``post`` seconds of an event."""

    def __init__(
        self,
        sink: MessageSink,
        *,
        trigger: Trigger,
        pre_s: float,
        post_s: float,
        ring_capacity: int = DEFAULT_RING_CAPACITY,
    ) -> None:
        if not pre_s >= 0.0 or not post_s >= 0.0:
            raise ValueError(f"pre and post must be >= 0 s, got {pre_s} and {post_s}")
        if ring_capacity < 1:
            raise ValueError(f"ring_capacity must be >= 1, got {ring_capacity}")
        self._sink = sink
        self.trigger = trigger
        self.pre_ns = round(pre_s * NS_PER_S)
        self.post_ns = round(post_s * NS_PER_S)
        self._ring: deque[tuple[msgspec.Struct, int, int | None, str | None]] = deque()
        self._capacity = ring_capacity
        self._until: int | None = None
        self.windows: list[list[int]] = []
        """``[start_ns, end_ns]`` of each (merged) window, in log time"""
        self.events = 0
        self.written = 0
        self.discarded = 0
        """messages that fell out of the ring without an event near them"""
        self.pre_truncated = 0
        """messages lost from a pre-trigger window because the ring was full"""

    def add(
        self,
        message: msgspec.Struct,
        *,
        log_time_ns: int,
        publish_time_ns: int | None = None,
        topic: str | None = None,
    ) -> None:
        watched = topic if topic is not None else type(message)._key.topic  # type: ignore[attr-defined]
        if self.trigger.observe(watched, message):
            self._event(log_time_ns)
        if self._until is not None and log_time_ns <= self._until:
            self._write(message, log_time_ns, publish_time_ns, topic)
            return
        ring = self._ring
        start = log_time_ns - self.pre_ns
        while ring and ring[0][1] < start:
            ring.popleft()
            self.discarded += 1
        if len(ring) >= self._capacity:
            ring.popleft()
            self.pre_truncated += 1
        ring.append((message, log_time_ns, publish_time_ns, topic))

    def _event(self, log_time_ns: int) -> None:
        self.events += 1
        start = log_time_ns - self.pre_ns
        end = log_time_ns + self.post_ns
        ring = self._ring
        while ring:  # empty while a window is open
            message, log_time, publish_time, topic = ring.popleft()
            if log_time >= start:
                self._write(message, log_time, publish_time, topic)
            else:
                self.discarded += 1
        if self._until is not None and start <= self._until:  # overlaps the last window
            self._until = max(self._until, end)
            self.windows[-1][1] = self._until
            return
        self._until = end
        self.windows.append([start, end])
        logger.debug("trigger %r: window from %d ns", self.trigger.text, start)

    def _write(
        self, message: msgspec.Struct, log_time_ns: int, publish_time_ns: int | None, topic: str | None
    ) -> None:
        if topic is None:
            self._sink.add(message, log_time_ns=log_time_ns, publish_time_ns=publish_time_ns)
        else:
            self._sink.add(message, log_time_ns=log_time_ns, publish_time_ns=publish_time_ns, topic=topic)
        self.written += 1

    def metadata(self) -> dict[str, str]:
        """The ``trigger`` metadata record: expression, pre/post, windows and counts."""
        windows = self.windows[:MAX_WINDOWS_LISTED]
        return {
            "expression": self.trigger.text,
            "pre_s": repr(self.pre_ns / NS_PER_S),
            "post_s": repr(self.post_ns / NS_PER_S),
            "events": str(self.events),
            "windows": json.dumps(windows),
            "window_count": str(len(self.windows)),
            "written": str(self.written),
            "discarded": str(self.discarded + len(self._ring)),
            "pre_truncated": str(self.pre_truncated),
        }
