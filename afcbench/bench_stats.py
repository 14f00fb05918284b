"""Timing and health statistics of a loop, published on ``bench/stats`` (SPEC §4).

One :class:`StatsWindow` per process: the loop calls :meth:`sample`, :meth:`latency`
and :meth:`miss` as things happen (cheap), and asks :meth:`due` once per iteration;
at 1 Hz it turns the window into a :class:`~afcbench.messages.BenchStats`. The
whole-run latencies are kept too (bounded), for the final summary a benchmark reads.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

from afcbench.messages import BenchStats
from afcbench.rt import NS_PER_S, LatencyStats

__all__ = ["StatsWindow", "RunTotals"]


@dataclass(frozen=True, kw_only=True)
class RunTotals:
    """Figures over a whole run (what ``--stats-json`` writes at exit)."""

    role: str
    samples: int
    wall_s: float
    rate_hz: float
    latency_p50_us: float
    latency_p99_us: float
    latency_p999_us: float
    latency_max_us: float
    latencies: int
    deadline_misses: int
    miss_ratio: float
    rejected: int
    watchdog_faults: int
    startup_samples: int = 0
    """samples taken before the loop closed (no command yet): not deadline misses"""
    cpu_s: float = 0.0
    """CPU seconds of this process, all threads, while the loop ran (no start-up)"""

    def as_dict(self) -> dict[str, Any]:
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in self.__dict__.items()}


class StatsWindow:
    """Counters of one loop; a 1 Hz window of them and the whole-run totals."""

    def __init__(self, *, role: str, start_ns: int, period_s: float = 1.0, run_capacity: int = 2_000_000) -> None:
        self.role = role
        self._start_ns = start_ns
        self._start_cpu_s = time.process_time()
        self._period_ns = int(period_s * NS_PER_S)
        self._window_start_ns = start_ns
        self._next_due_ns = start_ns + self._period_ns
        self._window = LatencyStats(capacity=20_000)
        self._run = LatencyStats(capacity=run_capacity)
        self._window_samples = 0
        self.samples = 0
        self.deadline_misses = 0
        self.startup_samples = 0

    def sample(self) -> None:
        self.samples += 1
        self._window_samples += 1

    def latency(self, latency_ns: int) -> None:
        self._window.add(latency_ns)
        self._run.add(latency_ns)

    def miss(self, count: int = 1) -> None:
        self.deadline_misses += count

    def startup(self, count: int = 1) -> None:
        """Samples that went unanswered before the loop's first command: the controller
        was not yet listening, which is no deadline miss."""
        self.startup_samples += count

    def due(self, now_ns: int) -> bool:
        return now_ns >= self._next_due_ns

    def publish(self, now_ns: int, *, rejected: int, watchdog_faults: int = 0, fault: bool = False) -> BenchStats:
        """The window's :class:`BenchStats`; starts the next window."""
        elapsed = max(now_ns - self._window_start_ns, 1)
        summary = self._window.summary()
        stats = BenchStats(
            role=self.role,
            rate_hz=self._window_samples * NS_PER_S / elapsed,
            latency_p50_us=_finite(summary.p50_us),
            latency_p99_us=_finite(summary.p99_us),
            latency_p999_us=_finite(summary.p999_us),
            deadline_misses=self.deadline_misses,
            samples=self.samples,
            rejected=rejected,
            watchdog_faults=watchdog_faults,
            fault=fault,
        )
        self._window.clear()
        self._window_samples = 0
        self._window_start_ns = now_ns
        self._next_due_ns = now_ns + self._period_ns
        return stats

    def totals(self, now_ns: int, *, rejected: int, watchdog_faults: int = 0) -> RunTotals:
        wall = max(now_ns - self._start_ns, 1) / NS_PER_S
        summary = self._run.summary()
        return RunTotals(
            role=self.role,
            samples=self.samples,
            wall_s=wall,
            rate_hz=self.samples / wall,
            latency_p50_us=summary.p50_us,
            latency_p99_us=summary.p99_us,
            latency_p999_us=summary.p999_us,
            latency_max_us=summary.max_us,
            latencies=summary.count,
            deadline_misses=self.deadline_misses,
            miss_ratio=self.deadline_misses / self.samples if self.samples else 0.0,
            rejected=rejected,
            watchdog_faults=watchdog_faults,
            startup_samples=self.startup_samples,
            cpu_s=time.process_time() - self._start_cpu_s,
        )


def _finite(value: float) -> float:
    """BenchStats fields must be finite JSON numbers: an empty window reports 0."""
    return value if math.isfinite(value) else 0.0
