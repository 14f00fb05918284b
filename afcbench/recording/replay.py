"""Replaying a recording on Zenoh, in its own timing, so a dashboard shows it as if live.

Every message of one run is put again on its bench key (``/plant/state`` ->
``afc/<bench>/plant/state``), as recorded (the JSON bytes of the file), in log-time
order, ``(log_time - first log_time) / speed`` after the start. Topics that are no bench
key (``/can/frames``) are skipped. The replayer declares ``alive/replay`` on the bench
(the dashboard's 'replay' badge).

Replaying puts ``plant/command`` on the bench, which would drive a real plant: it is
refused on a bench where an ``emulator`` (or a ``controller``, or another ``replay``) is
alive, and stops at once, with an error, if an emulator or a controller comes alive
there while it runs. Replay into a bench id of its own (``--bench replay``).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from afcbench.errors import AfcbenchError, RecordingError
from afcbench.keys import DEFAULT_BENCH, PREFIX, Key, key_expr, validate_bench_id
from afcbench.link.zenoh import declare_alive, list_alive
from afcbench.recording.reader import Recording

__all__ = ["BLOCKING_ROLES", "ReplayRefused", "ReplaySummary", "replay"]

logger = logging.getLogger(__name__)

ROLE = "replay"
BLOCKING_ROLES = ("emulator", "controller", "replay")
"""roles that, alive on the target bench, make replay refuse"""
_ABORTING_ROLES = frozenset({"emulator", "controller"})
_MIN_SLEEP_NS = 500_000
_MAX_SLEEP_S = 0.2
_JSON = zenoh.Encoding.APPLICATION_JSON


class ReplayRefused(AfcbenchError, RuntimeError):
    """Replay would publish into a live bench (an emulator or controller is alive there)."""


@dataclass(frozen=True)
class ReplaySummary:
    run: str
    messages: int
    """messages published, all passes together"""
    passes: int
    duration_s: float
    skipped_topics: tuple[str, ...]


@dataclass(frozen=True)
class _Schedule:
    keys: list[Key]
    topic_index: np.ndarray
    offsets_ns: np.ndarray
    payloads: list[bytes]
    skipped: tuple[str, ...]


def _schedule(recording: Recording, run: str) -> _Schedule:
    keys: list[Key] = []
    indices, times, payloads = [], [], []
    skipped = []
    for topic in recording.topics(run):
        try:
            key = Key(topic.lstrip("/"))
        except ValueError:
            skipped.append(topic)
            continue
        log_times, _ = recording.times(topic, run=run)
        keys.append(key)
        indices.append(np.full(len(log_times), len(keys) - 1, dtype=np.int32))
        times.append(log_times)
        payloads.extend(recording.payloads(topic, run=run))
    if skipped:
        logger.warning("not replayed (no bench key): %s", ", ".join(skipped))
    if not keys:
        raise RecordingError(f"{recording.path} run {run!r} has no topic of a bench key to replay")
    all_times = np.concatenate(times)
    order = np.argsort(all_times, kind="stable")
    start = all_times[order[0]] if len(order) else 0
    return _Schedule(
        keys=keys,
        topic_index=np.concatenate(indices)[order],
        offsets_ns=all_times[order] - start,
        payloads=[payloads[i] for i in order.tolist()],
        skipped=tuple(skipped),
    )


def _check_bench(session: zenoh.Session, bench: str) -> None:
    roles = list_alive(session, bench, timeout_s=1.0).get(bench, set())
    blocking = sorted(set(BLOCKING_ROLES) & roles)
    if blocking:
        raise ReplayRefused(
            f"refusing to replay into bench {bench!r}: {' and '.join(blocking)} alive there "
            f"(replay would put plant/command on a live bench); use another --bench"
        )


def replay(
    session: zenoh.Session,
    recording: Recording,
    *,
    bench: str = DEFAULT_BENCH,
    run: str | None = None,
    speed: float = 1.0,
    loop: bool = False,
    stop_event: threading.Event | None = None,
    ready: Callable[[], None] | None = None,
    max_passes: int | None = None,
) -> ReplaySummary:
    """Publish run ``run`` (default: the first) of ``recording`` on ``bench``.

    Returns after one pass (``loop``: when ``stop_event`` is set or after
    ``max_passes``). Raises :class:`ReplayRefused` if the bench is live.
    """
    validate_bench_id(bench)
    if not speed > 0.0 or speed == float("inf"):
        raise RecordingError(f"--speed must be a finite number > 0, got {speed}")
    if not recording.runs:
        raise RecordingError(f"{recording.path} holds no messages")
    label = recording.runs[0] if run is None else run
    if label not in recording.runs:
        raise RecordingError(f"{recording.path} has no run {label!r}; it has {recording.runs}")
    schedule = _schedule(recording, label)
    stop = stop_event if stop_event is not None else threading.Event()
    _check_bench(session, bench)
    intruders: list[str] = []

    def on_alive(sample: zenoh.Sample) -> None:
        role = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.PUT and role in _ABORTING_ROLES:
            intruders.append(role)
            stop.set()

    watcher = session.liveliness().declare_subscriber(f"{PREFIX}/{bench}/alive/*", on_alive)
    token = declare_alive(session, bench, ROLE)
    publishers = [
        session.declare_publisher(
            key_expr(bench, key), encoding=_JSON, congestion_control=zenoh.CongestionControl.BLOCK
        )
        for key in schedule.keys
    ]
    published = passes = 0
    started = time.monotonic()
    try:
        if ready is not None:
            ready()
        while not stop.is_set():
            published += _one_pass(schedule, publishers, speed=speed, stop=stop)
            passes += 1
            if not loop or (max_passes is not None and passes >= max_passes):
                break
    finally:
        for entity in (*publishers, token, watcher):
            try:
                entity.undeclare()
            except zenoh.ZError as err:
                logger.debug("undeclare %s: %s", entity, err)
    if intruders:
        raise ReplayRefused(
            f"replay stopped after {published} messages: {intruders[0]} came alive on bench {bench!r}"
        )
    return ReplaySummary(label, published, passes, time.monotonic() - started, schedule.skipped)


def _one_pass(schedule: _Schedule, publishers: list[Any], *, speed: float, stop: threading.Event) -> int:
    start = time.monotonic_ns()
    offsets = (schedule.offsets_ns / speed).astype(np.int64).tolist()
    topic_index = schedule.topic_index.tolist()
    payloads = schedule.payloads
    count = 0
    for offset, index, payload in zip(offsets, topic_index, payloads):
        due = start + offset
        while True:
            ahead = due - time.monotonic_ns()
            if ahead < _MIN_SLEEP_NS:
                break
            if stop.wait(min(ahead / 1e9, _MAX_SLEEP_S)):
                return count
        if count & 0xFF == 0 and stop.is_set():
            return count
        publishers[index].put(payload)
        count += 1
    return count
