"""Real-time helpers: the timer keeps its grid, the statistics are right, GC and
scheduler control restore what they change. Timing bounds are generous on purpose."""

from __future__ import annotations

import gc
import logging
import math
import os
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import ROOT

from afcbench.rt import (
    CPU_DMA_LATENCY,
    cpu_latency_request,
    DeadlineTimer,
    LatencyStats,
    SimulatedClock,
    WallClock,
    gc_frozen,
    try_realtime,
    LOOP_FIFO_PRIORITY,
    fifo_argument,
    fifo_permitted,
    loop_fifo_priority,
)

MS = 1_000_000


def test_simulated_timer_lands_exactly_on_the_grid() -> None:
    clock = SimulatedClock(start_ns=5)
    timer = DeadlineTimer(2 * MS, clock=clock)
    for k in range(1, 101):
        assert timer.wait() == 0
        assert clock.now_ns() == 5 + k * 2 * MS
    assert timer.periods == 100 and timer.misses == 0 and timer.skipped == 0


def test_simulated_timer_skips_missed_deadlines_but_stays_in_phase() -> None:
    clock = SimulatedClock()
    timer = DeadlineTimer(1 * MS, clock=clock)
    timer.wait()
    clock.advance(int(3.5 * MS))  # a stall of three and a half periods, now at 4.5 ms
    assert timer.wait() == int(0.5 * MS)  # the newest missed deadline (4 ms) fires at once
    assert timer.skipped == 2  # 2 ms and 3 ms are dropped, not fired in a burst
    assert timer.wait() == 0 and clock.now_ns() == 5 * MS  # back on the grid
    clock.advance(int(1.4 * MS))  # late, but not past the next deadline
    assert timer.wait() == int(0.4 * MS)
    assert timer.misses == 0 and timer.skipped == 2
    assert timer.wait() == 0 and clock.now_ns() == 7 * MS


def test_a_very_late_wake_counts_as_a_miss() -> None:
    class LateClock(SimulatedClock):
        def sleep_until_ns(self, deadline_ns: int) -> None:
            super().sleep_until_ns(deadline_ns + 3 * MS)

    timer = DeadlineTimer(2 * MS, clock=LateClock())
    assert timer.wait() == 3 * MS
    assert timer.misses == 1 and timer.max_lateness_ns == 3 * MS


def test_wall_timer_does_not_drift() -> None:
    period = 2 * MS
    periods = 250
    clock = WallClock()
    timer = DeadlineTimer(period, clock=clock)
    offsets = []  # wake-up time minus its deadline on the grid
    for k in range(periods):
        timer.wait()
        offsets.append(clock.now_ns() - (timer.start_ns + timer.tick * period))
        if k == 100:
            time.sleep(0.005)  # one slow iteration must not shift the later deadlines
    # Absolute deadlines: the offset stays at the wake-up jitter for the whole run. A timer
    # sleeping one period at a time would accumulate every overshoot (~25 ms over 250 periods).
    quarter = periods // 4
    early, late = np.median(offsets[:quarter]), np.median(offsets[-quarter:])
    assert late < 1 * MS, late
    assert late - early < 0.5 * MS, (early, late)
    assert timer.tick >= periods and timer.periods == periods


def test_wall_clock_sleep_reaches_its_deadline() -> None:
    clock = WallClock(spin_ns=100_000)
    deadline = clock.now_ns() + 3 * MS
    clock.sleep_until_ns(deadline)
    assert clock.now_ns() >= deadline


def test_bad_timer_arguments() -> None:
    with pytest.raises(ValueError):
        DeadlineTimer(0)
    with pytest.raises(ValueError):
        WallClock(spin_ns=-1)
    with pytest.raises(ValueError):
        SimulatedClock().advance(-1)


def test_latency_percentiles_on_known_data() -> None:
    stats = LatencyStats(capacity=5000)
    rng = np.random.default_rng(7)
    for us in rng.permutation(np.arange(1, 1001)):
        stats.add(int(us) * 1000)
    summary = stats.summary()
    assert summary.count == 1000 and summary.total == 1000
    assert summary.p50_us == 500.0
    assert summary.p99_us == 990.0
    assert summary.p999_us == 999.0
    assert summary.max_us == 1000.0


def test_latency_ring_keeps_only_the_most_recent_window() -> None:
    stats = LatencyStats(capacity=100)
    for i in range(1000):
        stats.add(i)
    assert len(stats) == 100 and stats.total == 1000
    assert stats.values_ns().tolist() == list(range(900, 1000))
    assert stats.summary().max_us == pytest.approx(0.999)
    stats.clear()
    assert len(stats) == 0 and stats.total == 1000
    empty = stats.summary()
    assert empty.count == 0 and math.isnan(empty.p99_us)
    for i in range(3):
        stats.add(10_000 * (i + 1))
    assert stats.values_ns().tolist() == [10_000, 20_000, 30_000]
    assert stats.summary().p50_us == 20.0
    with pytest.raises(ValueError):
        LatencyStats(capacity=0)


def test_latency_add_is_cheap() -> None:
    stats = LatencyStats(capacity=10_000)
    start = time.perf_counter()
    for i in range(100_000):
        stats.add(i)
    per_add_us = (time.perf_counter() - start) / 100_000 * 1e6
    assert per_add_us < 20.0  # generous: ~0.2 µs on this machine


def test_gc_frozen_disables_and_restores() -> None:
    assert gc.isenabled()
    with gc_frozen() as control:
        assert not gc.isenabled()
        assert gc.get_freeze_count() > 0
        assert control.collect() >= 0
    assert gc.isenabled() and gc.get_freeze_count() == 0
    with pytest.raises(RuntimeError):
        with gc_frozen():
            raise RuntimeError("loop failed")
    assert gc.isenabled()


def test_gc_frozen_keeps_a_disabled_collector_disabled() -> None:
    gc.disable()
    try:
        with gc_frozen():
            pass
        assert not gc.isenabled()
    finally:
        gc.enable()


def test_try_realtime_without_arguments_changes_nothing() -> None:
    result = try_realtime()
    assert not result.cpu_pinned and not result.fifo


def test_try_realtime_rejects_nonsense() -> None:
    with pytest.raises(ValueError):
        try_realtime(cpu=-1)
    with pytest.raises(ValueError):
        try_realtime(fifo_priority=0)
    with pytest.raises(ValueError):
        try_realtime(fifo_priority=100)


def test_try_realtime_logs_and_continues_on_an_unavailable_cpu(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="afcbench.rt"):
        result = try_realtime(cpu=100_000)
    assert not result.cpu_pinned
    assert any("not available" in r.getMessage() for r in caplog.records)


def test_try_realtime_pins_when_allowed() -> None:
    original = os.sched_getaffinity(0)
    cpu = min(original)
    try:
        assert try_realtime(cpu=cpu).cpu_pinned
        assert os.sched_getaffinity(0) == {cpu}
    finally:
        for tid in os.listdir("/proc/self/task"):  # every thread was pinned: unpin them all
            try:
                os.sched_setaffinity(int(tid), original)
            except ProcessLookupError:
                pass


def _child_prints(code: str) -> list[str]:
    """The words ``code`` prints, run in a child process (the test runner's scheduling is
    not touched)."""
    result = subprocess.run(
        [sys.executable, "-c", code], env=dict(os.environ, PYTHONPATH=str(ROOT)),
        capture_output=True, text=True, timeout=30,
    )
    assert result.returncode == 0, result.stderr
    return result.stdout.split()


def test_try_realtime_fifo_never_fails() -> None:
    """In a child process, so the test runner's scheduling is not touched."""
    code = (
        "import logging, os; logging.basicConfig(level=logging.INFO)\n"
        "from afcbench.rt import try_realtime\n"
        "r = try_realtime(fifo_priority=1)\n"
        "print(r.fifo, os.sched_getscheduler(0) == os.SCHED_FIFO)\n"
    )
    fifo, really = _child_prints(code)
    assert fifo == really  # reports what actually happened, whether permitted or not


def test_try_realtime_reaches_threads_started_before_it() -> None:
    """The reactive loops run on the link's receiving thread, started before the loop asks
    for SCHED_FIFO: every thread of the process gets it (in a child process)."""
    code = (
        "import os, threading, time\n"
        "from afcbench.rt import try_realtime\n"
        "tid = []; ready = threading.Event(); done = threading.Event()\n"
        "def body():\n"
        "    tid.append(threading.get_native_id()); ready.set(); done.wait(10)\n"
        "t = threading.Thread(target=body); t.start(); ready.wait(10)\n"
        "r = try_realtime(fifo_priority=1)\n"
        "print(r.fifo, os.sched_getscheduler(tid[0]) == os.SCHED_FIFO)\n"
        "done.set(); t.join()\n"
    )
    fifo, other_thread = _child_prints(code)
    if not fifo_permitted(1):
        pytest.skip("SCHED_FIFO is not permitted here (needs root or RLIMIT_RTPRIO)")
    assert fifo == other_thread == "True"


def test_loop_fifo_priority_auto_only_for_a_wall_clock_loop() -> None:
    expected = LOOP_FIFO_PRIORITY if fifo_permitted() else None
    assert loop_fifo_priority("auto", clock="wall") == expected
    assert loop_fifo_priority("auto", clock="lockstep") is None  # flat out: would starve the host
    assert loop_fifo_priority("off", clock="wall") is None
    assert loop_fifo_priority(None, clock="wall") is None
    assert loop_fifo_priority(7, clock="lockstep") == 7  # an explicit priority is obeyed


@pytest.mark.parametrize("text", ["0", "100", "fast", "1.5"])
def test_fifo_argument_rejects_nonsense(text: str) -> None:
    import argparse

    with pytest.raises(argparse.ArgumentTypeError):
        fifo_argument(text)
    assert fifo_argument("auto") == "auto" and fifo_argument("off") == "off" and fifo_argument("99") == 99


def _cpu_latency_target_us() -> int:
    with open(CPU_DMA_LATENCY, "rb") as device:  # the kernel's current target, a 32-bit int
        return int.from_bytes(device.read(4), sys.byteorder, signed=True)


def test_cpu_latency_request_holds_the_target_only_while_it_lasts() -> None:
    if not os.access(CPU_DMA_LATENCY, os.R_OK | os.W_OK):
        pytest.skip(f"{CPU_DMA_LATENCY} needs root here")
    before = _cpu_latency_target_us()
    with cpu_latency_request(7) as held:
        assert held is True
        assert _cpu_latency_target_us() == min(7, before)
    assert _cpu_latency_target_us() == before


def test_cpu_latency_request_asks_nothing_for_none_and_refuses_nonsense() -> None:
    with cpu_latency_request(None) as held:
        assert held is False
    with pytest.raises(ValueError, match=">= 0 us"), cpu_latency_request(-1):
        pass


def test_cpu_latency_request_without_the_device_warns_and_continues(
        monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture, tmp_path) -> None:
    # A device that cannot be opened (as without root): the loop runs on, with a warning.
    monkeypatch.setattr("afcbench.rt.CPU_DMA_LATENCY", str(tmp_path / "absent" / "cpu_dma_latency"))
    with caplog.at_level(logging.WARNING), cpu_latency_request(0) as held:
        assert held is False
    assert "cannot ask for a CPU wake-up latency of 0 us" in caplog.text
