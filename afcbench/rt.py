"""Real-time helpers: clocks, an absolute-deadline timer, latency statistics, GC and
scheduler control. Times are integer nanoseconds throughout.

The timer sleeps until ``spin_ns`` (200 µs) before each deadline and spins the rest
(NOTES: plain ``time.sleep`` overshoots by ~0.1 ms; spinning the whole period starves
the other core's threads). Deadlines are ``start + k * period``: lateness never
accumulates into drift.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import math
import os
import struct
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

__all__ = [
    "CPU_DMA_LATENCY",
    "LOOP_FIFO_PRIORITY",
    "Clock",
    "DeadlineTimer",
    "GcControl",
    "LatencyStats",
    "LatencySummary",
    "RealtimeResult",
    "fifo_argument",
    "fifo_permitted",
    "loop_fifo_priority",
    "SimulatedClock",
    "WallClock",
    "cpu_latency_request",
    "gc_frozen",
    "try_realtime",
]

_log = logging.getLogger(__name__)

NS_PER_S = 1_000_000_000
DEFAULT_SPIN_NS = 200_000


class Clock(ABC):
    """A source of time in integer nanoseconds that can wait for a deadline."""

    @abstractmethod
    def now_ns(self) -> int:
        """The current time, ns (monotonic; the epoch is the clock's own)."""

    @abstractmethod
    def sleep_until_ns(self, deadline_ns: int) -> None:
        """Return at (or as soon as possible after) ``deadline_ns``."""


class WallClock(Clock):
    """``time.monotonic_ns``; waits by sleeping, then spinning the last ``spin_ns``."""

    def __init__(self, *, spin_ns: int = DEFAULT_SPIN_NS) -> None:
        if spin_ns < 0:
            raise ValueError(f"spin_ns must be >= 0, got {spin_ns}")
        self.spin_ns = spin_ns

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def sleep_until_ns(self, deadline_ns: int) -> None:
        coarse = deadline_ns - self.spin_ns - time.monotonic_ns()
        if coarse > 0:
            time.sleep(coarse / NS_PER_S)
        while time.monotonic_ns() < deadline_ns:
            pass


class SimulatedClock(Clock):
    """Time that moves only when told to: ``advance`` or a wait that jumps to its deadline.

    Thread-safe; for the lockstep mode and for tests.
    """

    def __init__(self, *, start_ns: int = 0) -> None:
        self._lock = threading.Lock()
        self._now = int(start_ns)

    def now_ns(self) -> int:
        with self._lock:
            return self._now

    def advance(self, delta_ns: int) -> int:
        """Move time forward by ``delta_ns``; return the new time."""
        if delta_ns < 0:
            raise ValueError(f"a clock cannot go back ({delta_ns} ns)")
        with self._lock:
            self._now += int(delta_ns)
            return self._now

    def sleep_until_ns(self, deadline_ns: int) -> None:
        with self._lock:
            self._now = max(self._now, int(deadline_ns))


class DeadlineTimer:
    """Wakes every ``period_ns`` on an absolute grid ``start + k * period``.

    ``wait()`` returns the lateness of the wake-up (ns past its deadline). A wake-up more
    than ``miss_threshold_ns`` late (default: one period) is a deadline miss. After a
    stall, ``wait()`` returns at once for the newest deadline already past and skips the
    older ones (counted in ``skipped``): no burst of catch-up periods, and the grid stays
    in phase.
    """

    def __init__(
        self,
        period_ns: int,
        *,
        clock: Clock | None = None,
        start_ns: int | None = None,
        miss_threshold_ns: int | None = None,
    ) -> None:
        if int(period_ns) <= 0:
            raise ValueError(f"period_ns must be > 0, got {period_ns}")
        self.period_ns = int(period_ns)
        self.clock: Clock = clock if clock is not None else WallClock()
        self.miss_threshold_ns = self.period_ns if miss_threshold_ns is None else int(miss_threshold_ns)
        self._start_ns = self.clock.now_ns() if start_ns is None else int(start_ns)
        self._index = 0
        self.periods = 0
        self.misses = 0
        self.skipped = 0
        self.last_lateness_ns = 0
        self.max_lateness_ns = 0

    @property
    def start_ns(self) -> int:
        """The origin of the grid: deadline ``k`` is ``start_ns + k * period_ns``."""
        return self._start_ns

    @property
    def next_deadline_ns(self) -> int:
        return self._start_ns + (self._index + 1) * self.period_ns

    @property
    def tick(self) -> int:
        """Index of the last deadline waited for (1 after the first ``wait``)."""
        return self._index

    def wait(self) -> int:
        """Sleep until the next deadline; return how late the wake-up was, ns."""
        index = self._index + 1
        now = self.clock.now_ns()
        behind = (now - self._start_ns) // self.period_ns - index
        if behind > 0:  # deadlines already gone: do not fire them all at once
            self.skipped += behind
            index += behind
        deadline = self._start_ns + index * self.period_ns
        self.clock.sleep_until_ns(deadline)
        lateness = self.clock.now_ns() - deadline
        self._index = index
        self.periods += 1
        self.last_lateness_ns = lateness
        if lateness > self.max_lateness_ns:
            self.max_lateness_ns = lateness
        if lateness > self.miss_threshold_ns:
            self.misses += 1
        return lateness


@dataclass(frozen=True, slots=True)
class LatencySummary:
    """Percentiles of the recent window, µs (NaN when empty)."""

    count: int
    """samples in the window"""
    total: int
    """samples ever added"""
    p50_us: float
    p99_us: float
    p999_us: float
    max_us: float


class LatencyStats:
    """A ring of the most recent ``capacity`` latencies; ``add`` is O(1), no sorting.

    Percentiles are nearest-rank (the smallest sample with at least the given fraction
    of the window at or below it), computed on demand — call :meth:`summary` at ~1 Hz.
    """

    def __init__(self, *, capacity: int = 10_000) -> None:
        if capacity <= 0:
            raise ValueError(f"capacity must be > 0, got {capacity}")
        self.capacity = capacity
        self._ring = np.zeros(capacity, dtype=np.int64)
        self._next = 0
        self._filled = 0
        self.total = 0

    def add(self, latency_ns: int) -> None:
        """Record one latency, ns."""
        self._ring[self._next] = latency_ns
        self._next += 1
        if self._next == self.capacity:
            self._next = 0
        if self._filled < self.capacity:
            self._filled += 1
        self.total += 1

    def __len__(self) -> int:
        return self._filled

    def clear(self) -> None:
        """Forget the window (``total`` keeps counting)."""
        self._next = 0
        self._filled = 0

    def values_ns(self) -> np.ndarray:
        """The window's latencies, oldest first (a copy)."""
        if self._filled < self.capacity:
            return self._ring[: self._filled].copy()
        return np.concatenate((self._ring[self._next :], self._ring[: self._next]))

    def summary(self) -> LatencySummary:
        values = self.values_ns()
        if values.size == 0:
            nan = math.nan
            return LatencySummary(count=0, total=self.total, p50_us=nan, p99_us=nan, p999_us=nan, max_us=nan)
        values.sort()
        p50, p99, p999 = (_nearest_rank(values, per_mille) / 1e3 for per_mille in (500, 990, 999))
        return LatencySummary(
            count=int(values.size),
            total=self.total,
            p50_us=float(p50),
            p99_us=float(p99),
            p999_us=float(p999),
            max_us=float(values.max()) / 1e3,
        )


def _nearest_rank(sorted_values: np.ndarray, per_mille: int) -> float:
    """The smallest value with at least ``per_mille``/1000 of the samples at or below it
    (integer arithmetic: 99.9 % of 1000 samples is rank 999, not 1000 by rounding)."""
    rank = -(-sorted_values.size * per_mille // 1000)  # ceil
    return float(sorted_values[max(rank, 1) - 1])


class GcControl:
    """Handle given by :func:`gc_frozen` to collect at a moment of the loop's choosing."""

    def collect(self, generation: int = 0) -> int:
        """Run one collection of ``generation``; return how long it took, ns."""
        start = time.monotonic_ns()
        gc.collect(generation)
        return time.monotonic_ns() - start


@contextlib.contextmanager
def gc_frozen() -> Iterator[GcControl]:
    """Collect once, move every live object to the permanent generation and disable the
    automatic collector for the block (no GC pause mid-period); restore it afterwards.

    Long loops should call ``control.collect()`` between statistics windows.
    """
    was_enabled = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield GcControl()
    finally:
        gc.unfreeze()
        if was_enabled:
            gc.enable()


@dataclass(frozen=True, slots=True)
class RealtimeResult:
    """What :func:`try_realtime` managed to set."""

    cpu_pinned: bool
    fifo: bool


LOOP_FIFO_PRIORITY = 50
"""the SCHED_FIFO priority ``afcbench up`` gives a wall-clock loop when it may (ros2_control's)"""


def fifo_permitted(priority: int = LOOP_FIFO_PRIORITY) -> bool:
    """Whether this process may use SCHED_FIFO ``priority`` (root, or RLIMIT_RTPRIO)."""
    import resource

    if not hasattr(os, "SCHED_FIFO"):
        return False
    if os.geteuid() == 0:
        return True
    soft, _hard = resource.getrlimit(resource.RLIMIT_RTPRIO)
    return soft == resource.RLIM_INFINITY or soft >= priority


def fifo_argument(text: str) -> int | str | None:
    """argparse ``type=`` of a launcher's ``--fifo``: ``auto``, ``off`` or a priority 1-99."""
    import argparse

    if text in ("auto", "off"):
        return text
    try:
        priority = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not auto, off or a priority 1-99") from None
    if not 1 <= priority <= 99:
        raise argparse.ArgumentTypeError(f"priority {priority} is not in 1..99")
    return priority


def loop_fifo_priority(choice: int | str | None, *, clock: str) -> int | None:
    """The SCHED_FIFO priority a launcher gives the loop processes for ``--fifo choice``.

    ``auto``: :data:`LOOP_FIFO_PRIORITY` for a wall-clock loop when the process may use
    SCHED_FIFO, else none; never for lockstep, which runs flat out and would starve the
    host's other processes. ``off`` / None: none. A number: that priority.
    """
    if choice is None or choice == "off":
        return None
    if choice == "auto":
        return LOOP_FIFO_PRIORITY if clock == "wall" and fifo_permitted() else None
    return int(choice)


CPU_DMA_LATENCY = "/dev/cpu_dma_latency"
"""the kernel's PM QoS interface for the wake-up latency of every CPU"""


@contextlib.contextmanager
def cpu_latency_request(max_us: int | None) -> Iterator[bool]:
    """While the context lasts, ask the kernel (PM QoS, ``/dev/cpu_dma_latency``) to keep
    every CPU's wake-up from idle within ``max_us``: 0 keeps idle CPUs polling instead of
    halting, as cyclictest does by default and tuned's latency-performance profile does.

    Best effort, never required: None asks nothing; without the privilege (root) it
    logs a warning and yields False. The request ends when the context (or the process)
    does. It costs power, and on a virtual machine it can cost more than it saves:
    polling vCPUs look busy to the hypervisor (docs/bench.md has this host's figures).
    """
    if max_us is None:
        yield False
        return
    if max_us < 0:
        raise ValueError(f"the CPU wake-up latency must be >= 0 us, got {max_us}")
    try:
        fd = os.open(CPU_DMA_LATENCY, os.O_WRONLY)
    except OSError as err:
        _log.warning("cannot ask for a CPU wake-up latency of %d us (%s: %s); continuing without",
                     max_us, CPU_DMA_LATENCY, err.strerror)
        yield False
        return
    try:
        os.write(fd, struct.pack("i", max_us))
        _log.info("CPU wake-up latency held at %d us (%s)", max_us, CPU_DMA_LATENCY)
        yield True
    finally:
        os.close(fd)


def _threads() -> list[int]:
    """The thread ids of this process (Linux), or [0] (the calling thread) elsewhere."""
    try:
        return [int(tid) for tid in os.listdir("/proc/self/task")]
    except OSError:
        return [0]


def try_realtime(*, cpu: int | None = None, fifo_priority: int | None = None) -> RealtimeResult:
    """Pin this process to ``cpu`` and/or give it SCHED_FIFO ``fifo_priority``.

    Best effort, never required: what the OS does not permit is logged and skipped.
    Both apply to every thread the process has now (on Linux: zenoh's and python-can's
    receiving threads run the reactive loops) and are inherited by threads started later.
    Raises ValueError for nonsense arguments.
    """
    pinned = fifo = False
    if cpu is not None:
        if cpu < 0:
            raise ValueError(f"cpu must be >= 0, got {cpu}")
        try:
            allowed = os.sched_getaffinity(0)
            if cpu not in allowed:
                _log.warning("cpu %d is not available to this process (allowed: %s); not pinned", cpu, sorted(allowed))
            else:
                for tid in _threads():
                    with contextlib.suppress(ProcessLookupError):  # a thread that just ended
                        os.sched_setaffinity(tid, {cpu})
                pinned = True
                _log.info("pinned to cpu %d", cpu)
        except (AttributeError, OSError) as err:
            _log.warning("cannot pin to cpu %d (%s); continuing unpinned", cpu, err)
    if fifo_priority is not None:
        if not 1 <= fifo_priority <= 99:
            raise ValueError(f"fifo_priority must be in 1..99, got {fifo_priority}")
        try:
            for tid in _threads():
                with contextlib.suppress(ProcessLookupError):
                    os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(fifo_priority))
            fifo = True
            _log.info("SCHED_FIFO priority %d", fifo_priority)
        except (AttributeError, OSError) as err:
            _log.warning("cannot set SCHED_FIFO %d (%s); continuing with the normal scheduler", fifo_priority, err)
    return RealtimeResult(cpu_pinned=pinned, fifo=fifo)
