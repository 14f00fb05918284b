"""Counting what a recording is missing: gaps in the senders' ``seq`` counters.

``plant/state``, ``plant/command`` and ``controller/telemetry`` carry the sample counter
``seq``. A recording of a healthy bench holds every ``seq`` once, in order; each missing
one is counted as a gap. Telemetry may be decimated (one sample in N): its step is taken
as the smallest positive step seen, so a decimating controller is not reported as
losing N-1 messages in N. A ``seq`` that goes back (a restarted process) is counted as a
restart, not as a gap.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

from afcbench.keys import Key

__all__ = ["SEQ_TOPICS", "SeqStats", "SeqTracker"]

SEQ_TOPICS: tuple[str, ...] = (Key.STATE.topic, Key.COMMAND.topic, Key.TELEMETRY.topic)
_FIXED_STEP = {Key.STATE.topic: 1, Key.COMMAND.topic: 1}
"""topics published every sample: their step is 1, never inferred"""
_MAX_DISTINCT_STEPS = 4096


@dataclass(frozen=True)
class SeqStats:
    """The ``seq`` counters of one topic over a stretch of recording."""

    count: int
    first: int | None
    last: int | None
    step: int
    gaps: int
    """missing seq values"""
    gap_events: int
    """places where at least one was missing"""
    restarts: int
    """times seq went back or repeated"""

    def as_dict(self) -> dict[str, int | None]:
        return {
            "count": self.count,
            "first": self.first,
            "last": self.last,
            "step": self.step,
            "gaps": self.gaps,
            "gap_events": self.gap_events,
            "restarts": self.restarts,
        }


@dataclass
class _Topic:
    first: int | None = None
    last: int | None = None
    count: int = 0
    steps: Counter[int] = field(default_factory=Counter)
    restarts: int = 0


class SeqTracker:
    """Feed it every ``(topic, seq)`` in receive order; ask :meth:`stats` at any time."""

    def __init__(self) -> None:
        self._topics: dict[str, _Topic] = {}

    def observe(self, topic: str, seq: int) -> None:
        entry = self._topics.get(topic)
        if entry is None:
            entry = self._topics[topic] = _Topic()
        if entry.last is not None:
            step = seq - entry.last
            if step <= 0:
                entry.restarts += 1
            elif step in entry.steps or len(entry.steps) < _MAX_DISTINCT_STEPS:
                entry.steps[step] += 1
            else:  # thousands of distinct gap sizes: keep the count, fold the size
                entry.steps[max(entry.steps)] += 1
        if entry.count == 0:
            entry.first = seq
        entry.last = seq
        entry.count += 1

    def continue_from(self, other: SeqTracker) -> None:
        """Start from ``other``'s last seq per topic (counts zero): a message lost between
        two files of a split recording is counted in the second one."""
        for topic, entry in other._topics.items():
            self._topics[topic] = _Topic(last=entry.last)

    def stats(self) -> dict[str, SeqStats]:
        result: dict[str, SeqStats] = {}
        for topic, entry in self._topics.items():
            if entry.count == 0:
                continue
            step = _FIXED_STEP.get(topic) or (min(entry.steps) if entry.steps else 1)
            gaps = gap_events = 0
            for size, times in entry.steps.items():
                if size > step:
                    gaps += times * (-(-size // step) - 1)
                    gap_events += times
            result[topic] = SeqStats(
                count=entry.count,
                first=entry.first,
                last=entry.last,
                step=step,
                gaps=gaps,
                gap_events=gap_events,
                restarts=entry.restarts,
            )
        return result
