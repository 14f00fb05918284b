"""Coulomb friction with stiction, ``kc * sigma0`` of eq. (2)-(3), and kc(t) schedules."""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence

__all__ = ["FrictionSchedule", "sigma0", "friction_force"]


def sigma0(velocity: float, u: float, kc: float) -> float:
    """The friction model's signum, eq. (3): the fraction of kc the friction exerts."""
    if velocity > 0.0:
        return 1.0
    if velocity < 0.0:
        return -1.0
    if u > kc:
        return 1.0
    if u < -kc:
        return -1.0
    return u / kc if kc > 0.0 else 0.0


def friction_force(velocity: float, u: float, kc: float) -> float:
    """``kc * sigma0``, eq. (2); at rest with ``|u| <= kc`` it balances ``u`` exactly."""
    if velocity == 0.0 and abs(u) <= kc:
        return u
    return kc * sigma0(velocity, u, kc)


class FrictionSchedule:
    """kc(t): a constant, or steps ``[[t0, kc0], [t1, kc1], ...]`` (kc0 also before t0).

    ``set_level(kc, at=t)`` replaces the schedule from ``t`` on with a constant, which is
    what the brake lever (a put on ``plant/friction``) does.
    """

    __slots__ = ("_times", "_levels")

    def __init__(self, steps: float | Sequence[Sequence[float]]) -> None:
        if isinstance(steps, (int, float)):
            pairs = [(0.0, float(steps))]
        else:
            pairs = [(float(t), float(kc)) for t, kc in steps]
        if not pairs:
            raise ValueError("a friction schedule needs at least one level")
        for t, kc in pairs:
            if not (math.isfinite(t) and math.isfinite(kc)) or kc < 0.0:
                raise ValueError(f"friction step [{t}, {kc}]: kc must be finite and >= 0")
        if any(b[0] < a[0] for a, b in zip(pairs, pairs[1:])):
            raise ValueError("friction step times must be non-decreasing")
        self._times = [t for t, _ in pairs]
        self._levels = [kc for _, kc in pairs]

    def level_at(self, t: float) -> float:
        """kc at time ``t`` (right-continuous at a step)."""
        i = bisect.bisect_right(self._times, t) - 1
        return self._levels[max(i, 0)]

    def next_change_after(self, t: float) -> float:
        """The first step time strictly after ``t``, or ``inf``."""
        i = bisect.bisect_right(self._times, t)
        return self._times[i] if i < len(self._times) else math.inf

    def set_level(self, kc: float, *, at: float) -> None:
        """From time ``at`` on, kc is the constant ``kc``."""
        if not math.isfinite(kc) or kc < 0.0:
            raise ValueError(f"friction level {kc} must be finite and >= 0")
        i = bisect.bisect_left(self._times, at)
        self._times = self._times[:i] + [at]
        self._levels = self._levels[:i] + [kc]

    @property
    def steps(self) -> list[tuple[float, float]]:
        return list(zip(self._times, self._levels))
