"""Metrics of offline runs, computed block by block from the recorded samples of many runs.

Every metric is computed on the true position and the raw reference, like
:class:`~afcbench.simulate.RunSummary` (``e = reference - position`` at each sample
``t_k = k*Ts``, ``k = 0..n``):

- ``iae = Ts * sum |e_k|`` (rad*s), ``ise = Ts * sum e_k^2`` (rad^2*s), summed in sample
  order (so equal to ``simulate``'s to the last bit when the trajectories are);
- ``final_error = e_n``; ``max_abs_error = max |e_k|``;
- ``settling_at_<t>``: for a reference step at time ``t`` followed by a hold, the time from
  the step until ``|e|`` stays within ``max(2 % of the step height, epsilon)`` to the end
  of the hold (or of the run); ``inf`` when it is still outside at the hold's last sample;
  ``settling_time`` is the largest of them (``nan`` when the reference has no step);
- ``stuck_time``: ``Ts`` times the number of sample periods that start at rest (velocity
  exactly 0) with an input that cannot break the body away (``|u| <= kc``): the time the
  body spends held by stiction;
- ``kc_hat_error``: the mean of ``|kc_hat - kc|`` over the samples at which the body moves
  (velocity not 0), in input units (``nan`` if it never moves); for the ``none`` and
  ``integral`` schemes kc_hat stays at ``kc_hat0``;
- ``final_kc_hat``, ``final_kc``: at the last sample.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["METRICS", "MetricsAccumulator", "ReferenceStep", "RunMetrics", "reference_steps"]

METRICS: dict[str, tuple[str, str]] = {
    "iae": ("integral of |e| dt", "rad*s"),
    "ise": ("integral of e^2 dt", "rad^2*s"),
    "final_error": ("e at the last sample (ranked by magnitude)", "rad"),
    "max_abs_error": ("max |e| over the run", "rad"),
    "settling_time": ("the longest settling time after a reference step", "s"),
    "stuck_time": ("time held at rest by stiction", "s"),
    "kc_hat_error": ("mean |kc_hat - kc| while moving", "input units"),
    "final_kc_hat": ("kc_hat at the last sample", "input units"),
    "final_kc": ("kc at the last sample", "input units"),
}
"""metric name -> (description, unit)"""

SETTLING_FRACTION = 0.02


@dataclass(frozen=True, kw_only=True)
class RunMetrics:
    """The metrics of one run (see the module docstring for their definitions)."""

    label: str
    scheme: str
    samples: int
    iae: float
    ise: float
    final_error: float
    max_abs_error: float
    settling_time: float
    stuck_time: float
    kc_hat_error: float
    final_kc_hat: float
    final_kc: float
    settling: tuple[tuple[float, float], ...] = ()
    """``(step time, settling time)`` for each reference step followed by a hold"""

    def as_dict(self) -> dict[str, float | int | str]:
        """Flat: the fields, with one ``settling_at_<t>`` entry per reference step."""
        result: dict[str, float | int | str] = {
            name: getattr(self, name) for name in ("label", "scheme", "samples", *METRICS)
        }
        for time, value in self.settling:
            result[f"settling_at_{time:g}"] = value
        return result


@dataclass(frozen=True)
class ReferenceStep:
    time: float
    height: float
    hold_end: float
    """when the reference next moves (``inf``: held to the end)"""


def reference_steps(points: Sequence[Sequence[float]], *, repeat: bool, duration: float) -> list[ReferenceStep]:
    """The steps (equal-time points with different values) of a reference within ``duration``."""
    pts = [(float(t), float(v)) for t, v in points]
    if repeat:
        period = pts[-1][0] - pts[0][0]
        unrolled = []
        for m in range(int(math.ceil(duration / period)) + 1):
            unrolled.extend((t + m * period, v) for t, v in pts)
        pts = unrolled
    steps = []
    i = 0
    while i < len(pts):
        j = i
        while j + 1 < len(pts) and pts[j + 1][0] == pts[i][0]:
            j += 1
        height = pts[j][1] - pts[i][1]
        if j > i and height != 0.0 and pts[i][0] <= duration:
            end = j
            while end + 1 < len(pts) and pts[end + 1][1] == pts[j][1]:
                end += 1
            hold_end = pts[end][0] if end + 1 < len(pts) else math.inf
            if hold_end > pts[i][0]:
                steps.append(ReferenceStep(pts[i][0], height, hold_end))
        i = j + 1
    return steps


def _first_sample_at(t: float, Ts: float) -> int:
    """The first ``k`` with ``k*Ts >= t`` (as the sample times are computed)."""
    k = max(int(math.ceil(t / Ts)), 0)
    while k > 0 and (k - 1) * Ts >= t:
        k -= 1
    while k * Ts < t:
        k += 1
    return k


class MetricsAccumulator:
    """Accumulates the metrics of ``size`` runs from blocks of samples ``k0 .. k0+B-1``."""

    def __init__(self, *, size: int, Ts: float, n: int, steps: Sequence[ReferenceStep], epsilon: np.ndarray) -> None:
        self._Ts = Ts
        self._n = n
        self._iae = np.zeros(size)
        self._ise = np.zeros(size)
        self._max = np.zeros(size)
        self._stuck = np.zeros(size, dtype=np.int64)
        self._kc_error_sum = np.zeros(size)
        self._moving = np.zeros(size, dtype=np.int64)
        self._final = np.zeros((3, size))  # e, kc_hat, kc at the last sample
        self._steps = list(steps)
        self._windows = []
        for step in self._steps:
            start = _first_sample_at(step.time, Ts)
            end = n + 1 if math.isinf(step.hold_end) else min(_first_sample_at(step.hold_end, Ts), n + 1)
            band = np.maximum(SETTLING_FRACTION * abs(step.height), epsilon)
            self._windows.append((start, end, band))
        self._last_out = np.full((len(self._windows), size), -1, dtype=np.int64)

    def add_block(
        self, k0: int, *, error: np.ndarray, velocity: np.ndarray, kc_hat: np.ndarray,
        kc: np.ndarray, u: np.ndarray,
    ) -> None:
        """Samples ``k0 .. k0+len(error)-1`` of every run, one row per sample."""
        rows = error.shape[0]
        magnitude = np.abs(error)
        self._iae = np.cumsum(np.vstack([self._iae, magnitude]), axis=0)[-1]  # in sample order
        self._ise = np.cumsum(np.vstack([self._ise, error * error]), axis=0)[-1]
        self._max = np.maximum(self._max, magnitude.max(axis=0))
        periods = min(rows, self._n - k0)  # sample n starts no period
        at_rest = velocity[:periods] == 0.0
        self._stuck += np.count_nonzero(at_rest & (np.abs(u[:periods]) <= kc[:periods]), axis=0)
        moving = velocity != 0.0
        self._moving += np.count_nonzero(moving, axis=0)
        self._kc_error_sum += np.where(moving, np.abs(kc_hat - kc), 0.0).sum(axis=0)
        for w, (start, end, band) in enumerate(self._windows):
            lo, hi = max(start, k0), min(end, k0 + rows)
            if lo < hi:
                out = magnitude[lo - k0 : hi - k0] > band
                last = hi - 1 - np.argmax(out[::-1], axis=0)
                self._last_out[w] = np.where(out.any(axis=0), last, self._last_out[w])
        if k0 + rows == self._n + 1:
            self._final[:] = error[-1], kc_hat[-1], kc[-1]

    def finish(self, *, labels: Sequence[str], schemes: Sequence[str]) -> list[RunMetrics]:
        Ts = self._Ts
        settling = np.full((len(self._windows), len(labels)), np.nan)
        for w, ((start, end, _), step) in enumerate(zip(self._windows, self._steps)):
            if start < end:
                last = self._last_out[w]
                settled = np.maximum(last + 1, start) * Ts - step.time
                settling[w] = np.where(last == end - 1, np.inf, settled)
        with np.errstate(invalid="ignore", divide="ignore"):
            kc_hat_error = np.where(self._moving > 0, self._kc_error_sum / np.maximum(self._moving, 1), np.nan)
        result = []
        for i, (label, scheme) in enumerate(zip(labels, schemes)):
            column = settling[:, i]
            valid = column[~np.isnan(column)]
            result.append(RunMetrics(
                label=label, scheme=scheme, samples=self._n + 1,
                iae=float(self._iae[i] * Ts), ise=float(self._ise[i] * Ts),
                final_error=float(self._final[0, i]), max_abs_error=float(self._max[i]),
                settling_time=float(valid.max()) if valid.size else math.nan,
                stuck_time=float(self._stuck[i] * Ts), kc_hat_error=float(kc_hat_error[i]),
                final_kc_hat=float(self._final[1, i]), final_kc=float(self._final[2, i]),
                settling=tuple((step.time, float(column[w])) for w, step in enumerate(self._steps)),
            ))
        return result
