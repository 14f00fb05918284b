"""Piecewise-linear reference signals (SPEC §2 ``[reference]``).

A reference is a list of ``[t, position]`` points: linear between points, a step where two
points share a time (the later point wins from that instant on), held at the last value
afterwards, or repeated with the period of the last point when ``repeat`` is set.
"""

from __future__ import annotations

import bisect
from collections.abc import Sequence

__all__ = ["Reference"]


class Reference:
    """Position and velocity of a piecewise-linear reference at any time.

    ``at(t)`` is right-continuous: at a step time it returns the value after the step,
    and the slope is the one of the segment that starts at ``t``.
    """

    __slots__ = ("_times", "_values", "_slopes", "_period", "_t0", "_cursor")

    def __init__(
        self,
        points: Sequence[Sequence[float]],
        *,
        repeat: bool = False,
        start: float = 0.0,
    ) -> None:
        if not points:
            raise ValueError("a reference needs at least one point")
        times = [float(p[0]) for p in points]
        values = [float(p[1]) for p in points]
        if any(b < a for a, b in zip(times, times[1:])):
            raise ValueError("reference point times must be non-decreasing")
        # Segment i runs from times[i] to times[i+1]; zero-length segments are steps.
        slopes = []
        for i in range(len(times) - 1):
            dt = times[i + 1] - times[i]
            slopes.append((values[i + 1] - values[i]) / dt if dt > 0.0 else 0.0)
        slopes.append(0.0)
        self._times = times
        self._values = values
        self._slopes = slopes
        self._period = times[-1] - times[0] if repeat else 0.0
        if repeat and self._period <= 0.0:
            raise ValueError("a repeating reference needs points spanning a positive time")
        self._t0 = float(start)
        self._cursor = 0

    @property
    def start(self) -> float:
        """Plant time at which the reference's own time 0 falls."""
        return self._t0

    @property
    def points(self) -> list[tuple[float, float]]:
        return list(zip(self._times, self._values))

    def _local(self, t: float) -> float:
        tau = t - self._t0
        if self._period > 0.0 and tau >= self._times[-1]:
            tau = self._times[0] + (tau - self._times[0]) % self._period
        return tau

    def at(self, t: float) -> tuple[float, float]:
        """``(position, velocity)`` of the reference at plant time ``t``."""
        tau = self._local(t)
        times = self._times
        if tau < times[0]:
            return self._values[0], 0.0
        i = self._cursor
        # Fast path for monotonic time: stay in or step past the current segment.
        if not (times[i] <= tau and (i + 1 >= len(times) or tau < times[i + 1])):
            i = bisect.bisect_right(times, tau) - 1
            self._cursor = i
        return self._values[i] + self._slopes[i] * (tau - times[i]), self._slopes[i]
