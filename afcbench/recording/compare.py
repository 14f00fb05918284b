"""Metrics of recorded runs, side by side, and the rule that says B regressed.

The metrics are those of :class:`afcbench.simulate.RunSummary`, computed from the
recorded ``/controller/telemetry`` (``error`` = reference - position) on its plant time
``t`` (never ``log_time``, which is wall clock in a live recording):

- ``iae`` = sum of ``|e_k| * dt_k`` and ``ise`` = sum of ``e_k^2 * dt_k``, with
  ``dt_k = t_(k+1) - t_k`` and, for the last sample (or a step that is not positive,
  e.g. a restarted plant clock), the median step; for an offline run recorded at every
  sample this is the simulator's own ``sum * Ts``;
- ``max_abs_error`` = max ``|e_k|``; ``final_error`` = the last ``e``;
- ``final_kc_hat_error`` = ``|kc_hat - kc|`` at the end: the last telemetry ``kc_hat``
  against the last ``/plant/state`` ``friction_level`` (absent without ``/plant/state``).

**The rule.** Every metric is "lower is better" (``final_error`` by its magnitude). B is
worse than A on a metric when ``m_B - m_A > tolerance * |m_A| + atol`` (defaults: 1 %
and 1e-9, so that a run repeated bit for bit is never a regression); ``afcbench
compare`` exits 1 when B is worse on any metric of any run compared, 0 otherwise. A
metric missing from either file is shown and not judged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from afcbench.errors import RecordingError
from afcbench.keys import Key
from afcbench.recording.reader import Recording

__all__ = ["METRICS", "Comparison", "RunMetrics", "compare_runs", "metrics_of", "pair_runs"]

METRICS: tuple[tuple[str, str], ...] = (
    ("iae", "rad*s"),
    ("ise", "rad^2*s"),
    ("max_abs_error", "rad"),
    ("final_error", "rad"),
    ("final_kc_hat_error", "input"),
)
DEFAULT_TOLERANCE = 0.01
DEFAULT_ATOL = 1e-9


@dataclass(frozen=True)
class RunMetrics:
    """The metrics of one run of one recording."""

    label: str
    samples: int
    duration_s: float
    iae: float
    ise: float
    max_abs_error: float
    final_error: float
    final_kc_hat_error: float | None

    def value(self, name: str) -> float | None:
        value: float | None = getattr(self, name)
        return value


def metrics_of(recording: Recording, run: str | None = None) -> RunMetrics:
    """The metrics of ``run`` of ``recording`` (see module doc)."""
    label = recording.run_label(run)
    topics = recording.topics(label)
    if Key.TELEMETRY.topic not in topics:
        raise RecordingError(
            f"{recording.path} run {label!r} has no {Key.TELEMETRY.topic}: nothing to compare"
        )
    telemetry = recording.arrays(Key.TELEMETRY.topic, run=label)
    for name in ("t", "error", "kc_hat"):
        if name not in telemetry:
            raise RecordingError(f"{recording.path}: {Key.TELEMETRY.topic} has no field {name!r}")
    t = telemetry["t"].astype(np.float64)
    error = telemetry["error"].astype(np.float64)
    if t.size == 0:
        raise RecordingError(f"{recording.path} run {label!r}: {Key.TELEMETRY.topic} is empty")
    dt = _steps(t)
    absolute = np.abs(error)
    kc_hat_error = None
    if Key.STATE.topic in topics:
        state = recording.arrays(Key.STATE.topic, run=label)
        if "friction_level" in state and state["friction_level"].size:
            kc_hat_error = abs(float(telemetry["kc_hat"][-1]) - float(state["friction_level"][-1]))
    return RunMetrics(
        label=label,
        samples=int(t.size),
        duration_s=float(t[-1] - t[0]),
        iae=float(np.sum(absolute * dt)),
        ise=float(np.sum(error * error * dt)),
        max_abs_error=float(absolute.max()),
        final_error=float(error[-1]),
        final_kc_hat_error=kc_hat_error,
    )


def _steps(t: np.ndarray) -> np.ndarray:
    if t.size == 1:
        return np.zeros(1)
    steps = np.diff(t)
    positive = steps[steps > 0.0]
    typical = float(np.median(positive)) if positive.size else 0.0
    steps = np.where(steps > 0.0, steps, typical)
    return np.append(steps, typical)


@dataclass(frozen=True)
class Comparison:
    """One metric of one pair of runs."""

    run_a: str
    run_b: str
    metric: str
    a: float | None
    b: float | None
    worse: bool

    @property
    def change(self) -> float | None:
        """Relative change of the judged magnitude, B against A (None if not defined)."""
        if self.a is None or self.b is None:
            return None
        a, b = _judged(self.metric, self.a), _judged(self.metric, self.b)
        if a == 0.0:
            return 0.0 if b == 0.0 else math.inf
        return (b - a) / a


def _judged(metric: str, value: float) -> float:
    return abs(value) if metric == "final_error" else value


def is_worse(metric: str, a: float, b: float, *, tolerance: float, atol: float) -> bool:
    """The rule of the module doc for one metric."""
    judged_a, judged_b = _judged(metric, a), _judged(metric, b)
    return judged_b - judged_a > tolerance * abs(judged_a) + atol


def compare_runs(
    a: RunMetrics, b: RunMetrics, *, tolerance: float = DEFAULT_TOLERANCE, atol: float = DEFAULT_ATOL
) -> list[Comparison]:
    if not tolerance >= 0.0 or not atol >= 0.0:
        raise RecordingError(f"--tolerance and --atol must be >= 0, got {tolerance} and {atol}")
    result = []
    for name, _unit in METRICS:
        value_a, value_b = a.value(name), b.value(name)
        worse = (
            value_a is not None
            and value_b is not None
            and is_worse(name, value_a, value_b, tolerance=tolerance, atol=atol)
        )
        result.append(Comparison(a.label, b.label, name, value_a, value_b, worse))
    return result


def pair_runs(a: Recording, b: Recording, runs: list[str] | None) -> list[tuple[str, str]]:
    """Which run of A is compared with which run of B.

    No ``runs``: the only run of each, or every run by label when both hold the same
    labels. One label: that run in both. Two: A's run, then B's.
    """
    if runs:
        if len(runs) > 2:
            raise RecordingError(f"--run takes one label (both files) or two (A's, B's), got {len(runs)}")
        label_a, label_b = runs[0], runs[-1]
        for recording, label in ((a, label_a), (b, label_b)):
            if label not in recording.runs:
                raise RecordingError(f"{recording.path} has no run {label!r}; it has {recording.runs}")
        return [(label_a, label_b)]
    if len(a.runs) == 1 and len(b.runs) == 1:
        return [(a.runs[0], b.runs[0])]
    if a.runs == b.runs and a.runs:
        return [(label, label) for label in a.runs]
    raise RecordingError(
        f"{a.path} has runs {a.runs} and {b.path} has runs {b.runs}: say which with --run"
    )
