"""The dashboard's model of a bench, fed by Zenoh subscribers.

Backpressure, per stream (STYLE: "Backpressure is a decision"):

- ``controller/telemetry`` (400 Hz - 10 kHz) and ``plant/state``: no Python runs per
  sample. Each goes into a zenoh ``RingChannel`` (Rust side; the oldest sample is
  dropped when it is full: capacity 8192 for telemetry, 1 for the state, of which only
  the newest matters). :meth:`BenchModel.poll`, called by the dashboard's refresh
  thread at ~20 Hz, drains them: every telemetry sample is decoded and validated, and
  kept in a fixed-size numpy ring (oldest rows overwritten) only if at least
  ``1/keep_rate_hz`` of plant time has passed since the last kept one. The newest
  state's ``friction_level`` is written into each kept row as the *true* kc, so that
  kc_hat and kc share one time axis.
- ``bench/stats`` (1 Hz per role) and ``alive/<role>`` liveliness: small callbacks that
  store and return (the newest per role plus a short history; a set of roles).

So zenoh's threads never wait on the dashboard, and a dashboard that falls behind
loses the oldest telemetry, never blocks a publisher. Invalid payloads are counted by
kind (``rejected``) and dropped.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from afcbench import messages
from afcbench.errors import MessageError
from afcbench.keys import Key, key_expr
from afcbench.messages import BenchStats, PlantState, Telemetry

__all__ = ["BenchModel", "SignalRing", "Trace", "StatsPoint", "TRACE_COLUMNS"]

_log = logging.getLogger(__name__)

TRACE_COLUMNS = (
    "t", "reference", "position", "error", "u_nominal", "compensation", "u", "kc_hat", "kc",
)
"""The columns of the telemetry ring: telemetry fields, ``position = reference - error``
and ``kc``, the plant's friction_level when the row was kept."""


class SignalRing:
    """A fixed-size ring of float rows; appending overwrites the oldest. Not locked."""

    def __init__(self, columns: tuple[str, ...], *, capacity: int) -> None:
        if capacity <= 1:
            raise ValueError(f"capacity must be > 1, got {capacity}")
        self.columns = columns
        self.capacity = capacity
        self._data = np.zeros((capacity, len(columns)), dtype=np.float64)
        self._next = 0
        self._filled = 0

    def __len__(self) -> int:
        return self._filled

    def append(self, row: tuple[float, ...]) -> None:
        self._data[self._next] = row
        self._next = (self._next + 1) % self.capacity
        if self._filled < self.capacity:
            self._filled += 1

    def clear(self) -> None:
        self._next = 0
        self._filled = 0

    def last_row(self) -> np.ndarray | None:
        if self._filled == 0:
            return None
        return self._data[(self._next - 1) % self.capacity].copy()

    def window(self, span: float) -> np.ndarray:
        """The rows whose first column lies within ``span`` of the newest, oldest first (a copy)."""
        if self._filled == 0:
            return np.empty((0, len(self.columns)))
        if self._filled < self.capacity:
            rows = self._data[: self._filled]
        else:
            rows = np.concatenate((self._data[self._next :], self._data[: self._next]))
        t = rows[:, 0]
        start = int(np.searchsorted(t, t[-1] - span, side="left"))
        return rows[start:].copy()


@dataclass(frozen=True, slots=True)
class Trace:
    """A window of the telemetry ring, one array per column."""

    t: np.ndarray
    reference: np.ndarray
    position: np.ndarray
    error: np.ndarray
    u_nominal: np.ndarray
    compensation: np.ndarray
    u: np.ndarray
    kc_hat: np.ndarray
    kc: np.ndarray

    @classmethod
    def from_rows(cls, rows: np.ndarray) -> Trace:
        return cls(*(rows[:, i].copy() for i in range(len(TRACE_COLUMNS))))

    def __len__(self) -> int:
        return int(self.t.size)

    def decimated(self, max_points: int) -> Trace:
        """At most ``max_points`` rows, by taking every n-th (always keeping the newest)."""
        n = len(self)
        if n <= max_points:
            return self
        stride = -(-n // max_points)
        index = np.arange(n - 1, -1, -stride)[::-1]
        return Trace(*(getattr(self, name)[index] for name in TRACE_COLUMNS))


@dataclass(frozen=True, slots=True)
class StatsPoint:
    """One ``bench/stats`` report as it arrived."""

    received: float
    """time.monotonic() at arrival, s"""
    stats: BenchStats


class _Rate:
    """Events per second of a counter, over windows of at least half a second."""

    def __init__(self) -> None:
        self.count = 0
        self._last_count = 0
        self._last_time = time.monotonic()
        self.per_second = 0.0

    def sample(self) -> float:
        now = time.monotonic()
        elapsed = now - self._last_time
        if elapsed >= 0.5:
            self.per_second = (self.count - self._last_count) / elapsed
            self._last_count, self._last_time = self.count, now
        return self.per_second


TELEMETRY_RING = 8192
"""zenoh-side telemetry queue: > 0.8 s at 10 kHz between two polls"""


class BenchModel:
    """Everything the dashboard knows about bench ``bench``.

    Call :meth:`poll` periodically (it drains the fast streams); ``history_s`` of
    telemetry is kept at up to ``keep_rate_hz`` rows per second of plant time. Call
    :meth:`close` to undeclare the subscribers (the session is the caller's).
    """

    def __init__(
        self,
        session: zenoh.Session,
        *,
        bench: str,
        history_s: float = 120.0,
        keep_rate_hz: float = 200.0,
        stats_history: int = 300,
    ) -> None:
        if keep_rate_hz <= 0:
            raise ValueError(f"keep_rate_hz must be > 0, got {keep_rate_hz}")
        self.bench = bench
        self._lock = threading.Lock()
        self._keep_dt = 1.0 / keep_rate_hz
        self._ring = SignalRing(TRACE_COLUMNS, capacity=int(history_s * keep_rate_hz) + 1)
        self._ring_lock = threading.Lock()
        self._last_kept_t = -float("inf")
        self._state: PlantState | None = None
        self._telemetry: Telemetry | None = None
        self._stats: dict[str, deque[StatsPoint]] = {}
        self._stats_history = stats_history
        self._alive: set[str] = set()
        self._rejected: dict[str, int] = {}
        self._logged_kinds: set[str] = set()
        self.state_rate = _Rate()
        self.telemetry_rate = _Rate()
        self._state_subscriber = session.declare_subscriber(
            key_expr(bench, Key.STATE), zenoh.handlers.RingChannel(1))
        self._telemetry_subscriber = session.declare_subscriber(
            key_expr(bench, Key.TELEMETRY), zenoh.handlers.RingChannel(TELEMETRY_RING))
        self._subscribers: list[Any] = [
            self._state_subscriber,
            self._telemetry_subscriber,
            session.declare_subscriber(key_expr(bench, Key.STATS), self._on_stats),
            session.liveliness().declare_subscriber(key_expr(bench, "alive/*"), self._on_alive, history=True),
        ]

    def _decode(self, cls: type, sample: zenoh.Sample) -> Any:
        try:
            return messages.decode(cls, sample.payload.to_bytes())
        except MessageError as err:
            with self._lock:
                self._rejected[err.kind] = self._rejected.get(err.kind, 0) + 1
                first = err.kind not in self._logged_kinds
                self._logged_kinds.add(err.kind)
            if first:
                _log.warning("rejected a message on %s: %s (further ones of this kind are counted)",
                             sample.key_expr, err)
            return None

    # -- the fast streams, drained by the refresh thread --------------------------------

    def poll(self) -> int:
        """Drain ``plant/state`` and ``controller/telemetry``; return the telemetry samples read."""
        sample = self._state_subscriber.try_recv()
        if sample is not None:
            state: PlantState | None = self._decode(PlantState, sample)
            if state is not None:
                previous = self._state
                # samples published since the last one we saw (the ring kept only the newest)
                self.state_rate.count += state.seq - previous.seq if previous and state.seq > previous.seq else 1
                self._state = state
        # Rows are kept once the plant's friction level is known (kc is a column; a NaN
        # would blank its chart): telemetry before the first plant/state is not plotted.
        kc = self._state.friction_level if self._state is not None else None
        read = 0
        while (sample := self._telemetry_subscriber.try_recv()) is not None:
            read += 1
            telemetry: Telemetry | None = self._decode(Telemetry, sample)
            if telemetry is None:
                continue
            self._telemetry = telemetry
            t = telemetry.t
            if kc is None or self._last_kept_t <= t < self._last_kept_t + self._keep_dt:
                continue
            row = (
                t, telemetry.reference, telemetry.reference - telemetry.error, telemetry.error,
                telemetry.u_nominal, telemetry.compensation, telemetry.u, telemetry.kc_hat, kc,
            )
            with self._ring_lock:
                if t < self._last_kept_t:  # plant time went back: a new run; start afresh
                    self._ring.clear()
                self._ring.append(row)
            self._last_kept_t = t
        self.telemetry_rate.count += read
        return read

    # -- the slow streams: zenoh callbacks that store and return ----------------------

    def _on_stats(self, sample: zenoh.Sample) -> None:
        stats: BenchStats | None = self._decode(BenchStats, sample)
        if stats is None:
            return
        point = StatsPoint(received=time.monotonic(), stats=stats)
        with self._lock:
            history = self._stats.get(stats.role)
            if history is None:
                history = self._stats[stats.role] = deque(maxlen=self._stats_history)
            history.append(point)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        role = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self._alive.discard(role)
            else:
                self._alive.add(role)

    # -- readers (the plot thread, the status panel, tests) ---------------------------

    def trace(self, window_s: float) -> Trace:
        """The last ``window_s`` seconds (plant time) of telemetry kept so far."""
        with self._ring_lock:
            rows = self._ring.window(window_s)
        return Trace.from_rows(rows)

    @property
    def state(self) -> PlantState | None:
        """The newest ``plant/state`` read by :meth:`poll`."""
        return self._state

    @property
    def telemetry(self) -> Telemetry | None:
        """The newest ``controller/telemetry`` read by :meth:`poll`."""
        return self._telemetry

    @property
    def alive(self) -> set[str]:
        with self._lock:
            return set(self._alive)

    @property
    def rejected(self) -> dict[str, int]:
        with self._lock:
            return dict(self._rejected)

    def stats(self) -> dict[str, StatsPoint]:
        """The newest ``bench/stats`` of each role."""
        with self._lock:
            return {role: history[-1] for role, history in self._stats.items() if history}

    def stats_history(self, role: str) -> list[StatsPoint]:
        with self._lock:
            return list(self._stats.get(role, ()))

    def close(self) -> None:
        subscribers, self._subscribers = self._subscribers, []
        for subscriber in subscribers:
            try:
                subscriber.undeclare()
            except zenoh.ZError as err:  # the session may be closed already
                _log.debug("undeclare %s: %s", subscriber, err)
