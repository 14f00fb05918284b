"""The live recorder: every message of a bench's Zenoh keys into MCAP (SPEC §6).

It runs in a process of its own (``afcbench record``) so that it can never slow the
bench's loops. Zenoh's callbacks only stamp the receive time and append the raw payload
to a bounded queue; what does not fit is counted per topic (``dropped``), never silently
lost. One thread — the caller of :meth:`Recorder.run` — drains the queue, validates each
payload against its message struct (an invalid one is counted per topic and kind in
``rejected`` and not written), counts ``seq`` gaps, writes, and closes the open chunk at
least every ``flush_interval_s`` (0.5 s), so a recorder killed with ``kill -9`` loses at
most about that much; a stop request (SIGINT/SIGTERM in the CLI) finishes the file
properly.

In CAN mode (``can_bus`` set, ``afcbench record --transport can``) a
:class:`~afcbench.link.can_tap.CanTap` listens on the bench's bus too: every raw frame goes
on ``/can/frames`` (a :class:`~afcbench.messages.CanFrame`, ``publish_time`` the bus's
timestamp) and the ``plant/command`` decoded from the frames on ``/plant/command``, through
the same bounded queue and drop accounting as Zenoh's samples. The ``plant/state`` decoded
from the bus is not written: the emulator mirrors its states on Zenoh in CAN mode, and
``/plant/state`` comes from there (once).

Every file ends with a ``recorder`` metadata record (JSON values): ``messages`` written
and ``received`` per topic, ``gaps`` per topic, ``seq`` (first/last/step/gaps/restarts
per topic), ``dropped`` per topic, ``rejected`` per topic and kind, the queue's capacity
and high-water mark, and why the file ended.
"""

from __future__ import annotations

import json
import logging
import platform
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import zenoh

from afcbench import __version__, messages
from afcbench.errors import MessageError, RecordingError, TransportError
from afcbench.keys import DEFAULT_BENCH, Key, key_expr, validate_bench_id
from afcbench.link.zenoh import declare_alive, publish_time_ns
from afcbench.recording.gaps import SEQ_TOPICS, SeqTracker
from afcbench.recording.split import SplitWriter
from afcbench.recording.trigger import parse_trigger
from afcbench.recording.window import MessageSink, TriggeredSink
from afcbench.recording.writer import RecordingWriter, versions

if TYPE_CHECKING:
    from afcbench.link.can import CanBusConfig
    from afcbench.link.can_tap import CanTap

__all__ = ["Recorder", "RecorderOptions", "RecordingSummary", "session_metadata"]

logger = logging.getLogger(__name__)

ROLE = "recorder"
RECORDED_KEYS: tuple[Key, ...] = tuple(Key)
"""every key of a bench: the SPEC §6 topics, plus ``reference`` on ``/reference``"""
_DRAIN_BATCH = 5_000
_IDLE_WAIT_S = 0.005
_UNDECLARE_SETTLE_S = 0.05
_UNDECLARE_TIMEOUT_S = 3.0


@dataclass(frozen=True, kw_only=True)
class RecorderOptions:
    """What to record and how; see ``afcbench record --help``."""

    out: Path
    bench: str = DEFAULT_BENCH
    duration_s: float | None = None
    """stop after this many wall seconds (None: until stopped)"""
    split_size: int | None = None
    split_time_s: float | None = None
    trigger: str | None = None
    pre_s: float = 2.0
    post_s: float = 5.0
    queue_capacity: int = 100_000
    flush_interval_s: float = 0.5
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    """extra metadata records (e.g. ``scenario``, ``parameters``) for every file"""
    can_bus: CanBusConfig | None = None
    """the bench's CAN bus (``--transport can``): also record ``/can/frames`` and the
    ``/plant/command`` carried on it (see the module docstring)"""

    def __post_init__(self) -> None:
        validate_bench_id(self.bench)
        if self.duration_s is not None and not self.duration_s > 0.0:
            raise RecordingError(f"--duration must be > 0 s, got {self.duration_s}")
        if self.queue_capacity < 1:
            raise RecordingError(f"queue capacity must be >= 1, got {self.queue_capacity}")
        if not 0.0 < self.flush_interval_s <= 1.0:
            raise RecordingError(f"flush interval must be in (0, 1] s, got {self.flush_interval_s}")
        if not self.pre_s >= 0.0 or not self.post_s >= 0.0:
            raise RecordingError(f"--pre and --post must be >= 0 s, got {self.pre_s} and {self.post_s}")
        if self.trigger is not None:
            parse_trigger(self.trigger)  # a bad expression fails here, before anything opens


@dataclass(frozen=True)
class RecordingSummary:
    """What a recording session wrote and what it could not."""

    paths: list[Path]
    messages: dict[str, int]
    """written, per topic"""
    received: dict[str, int]
    """valid messages received, per topic"""
    gaps: dict[str, int]
    dropped: dict[str, int]
    rejected: dict[str, dict[str, int]]
    duration_s: float
    stop_reason: str
    trigger: dict[str, str] | None = None

    @property
    def total(self) -> int:
        return sum(self.messages.values())


def session_metadata(bench: str) -> dict[str, str]:
    """The ``afcbench`` metadata record of a live recording: host and versions."""
    import numpy

    return {
        "version": __version__,
        "mode": "record",
        "bench": bench,
        "host": platform.node(),
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "zenoh": getattr(zenoh, "__version__", "unknown"),
        **{name: value for name, value in versions().items() if name != "python"},
        "created_unix_ns": str(time.time_ns()),
    }


_Item = tuple[str, bytes, int, int | None]


class _Intake:
    """Zenoh's side: one callback per key that stamps, copies and enqueues — nothing else."""

    def __init__(self, capacity: int) -> None:
        self.queue: deque[_Item] = deque()
        self.capacity = capacity
        self._lock = threading.Lock()
        self.dropped: Counter[str] = Counter()
        self.not_put: Counter[str] = Counter()

    def callback_for(self, topic: str) -> Callable[[zenoh.Sample], None]:
        queue = self.queue
        capacity = self.capacity
        put_kind = zenoh.SampleKind.PUT

        def on_sample(sample: zenoh.Sample) -> None:
            log_time = time.time_ns()
            if sample.kind != put_kind:  # a fresh enum object each time: `is` fails
                with self._lock:
                    self.not_put[topic] += 1
                return
            if len(queue) >= capacity:
                with self._lock:
                    self.dropped[topic] += 1
                return
            queue.append((topic, sample.payload.to_bytes(), log_time, publish_time_ns(sample)))

        return on_sample

    def put(self, topic: str, payload: bytes, log_time: int, publish_time: int | None) -> None:
        """Enqueue one item, or count it as dropped when the queue is full (the CAN tap's side)."""
        if len(self.queue) >= self.capacity:
            with self._lock:
                self.dropped[topic] += 1
            return
        self.queue.append((topic, payload, log_time, publish_time))

    def counts(self) -> tuple[Counter[str], Counter[str]]:
        with self._lock:
            return Counter(self.dropped), Counter(self.not_put)


def _undeclare(entities: list[Any]) -> None:
    """Undeclare zenoh entities from a helper thread, waiting at most a few seconds: the
    file is finished next, even if zenoh is slow to let go."""

    def undeclare_all() -> None:
        for entity in entities:
            try:
                entity.undeclare()
            except zenoh.ZError as err:  # the session may be gone already
                logger.debug("undeclare %s: %s", entity, err)

    helper = threading.Thread(target=undeclare_all, name="recorder-undeclare", daemon=True)
    helper.start()
    helper.join(_UNDECLARE_TIMEOUT_S)
    if helper.is_alive():
        logger.warning("zenoh did not undeclare the recorder's subscribers within %g s; "
                       "finishing the file anyway", _UNDECLARE_TIMEOUT_S)


class Recorder:
    """Record bench ``options.bench`` over ``session`` (owned by the caller)."""

    def __init__(self, session: zenoh.Session, options: RecorderOptions) -> None:
        self.session = session
        self.options = options
        self._trigger = parse_trigger(options.trigger) if options.trigger is not None else None
        self._classes = {key.topic: messages.MESSAGE_OF_KEY[key] for key in RECORDED_KEYS}
        self._intake = _Intake(options.queue_capacity)
        self._session_seq = SeqTracker()
        self._file_seq = SeqTracker()
        self._received: Counter[str] = Counter()
        self._written: Counter[str] = Counter()
        self._file_received: Counter[str] = Counter()
        self._rejected: Counter[tuple[str, str]] = Counter()
        self._file_rejected: Counter[tuple[str, str]] = Counter()
        self._dropped_reported: Counter[str] = Counter()
        self._not_put_reported: Counter[str] = Counter()
        self._high_water = 0
        self._file_opened_ns = time.time_ns()
        self._stop_reason = "stopped"
        self._closing = False
        self._window: TriggeredSink | None = None
        self._tap: CanTap | None = None
        if options.can_bus is not None:
            from afcbench.link.can_tap import CAN_FRAMES_TOPIC

            self._classes[CAN_FRAMES_TOPIC] = messages.CanFrame

    # -- the file side ------------------------------------------------------------------

    def _open_files(self) -> tuple[SplitWriter, MessageSink]:
        bench = self.options.bench
        metadata = dict(self.options.metadata)
        metadata["afcbench"] = {**metadata.get("afcbench", {}), **session_metadata(bench)}
        files = SplitWriter(
            self.options.out,
            metadata=metadata,
            split_size=self.options.split_size,
            split_time_s=self.options.split_time_s,
            on_close=self._write_file_stats,
        )
        sink: MessageSink = files
        if self._trigger is not None:
            self._window = TriggeredSink(
                files, trigger=self._trigger, pre_s=self.options.pre_s, post_s=self.options.post_s
            )
            sink = self._window
        return files, sink

    def _write_file_stats(self, writer: RecordingWriter, index: int) -> None:
        """``on_close`` of every file: its ``recorder`` (and ``trigger``) records."""
        dropped, not_put = self._intake.counts()
        file_dropped = dropped - self._dropped_reported
        file_not_put = not_put - self._not_put_reported
        self._dropped_reported, self._not_put_reported = dropped, not_put
        rejected: dict[str, dict[str, int]] = {}
        for (topic, kind), count in sorted(self._file_rejected.items()):
            rejected.setdefault(topic, {})[kind] = count
        for topic, count in file_not_put.items():
            rejected.setdefault(topic, {})["delete"] = count
        seq = {topic: stats.as_dict() for topic, stats in self._file_seq.stats().items()}
        record = {
            "bench": self.options.bench,
            "file_index": str(index),
            "opened_unix_ns": str(self._file_opened_ns),
            "closed_unix_ns": str(time.time_ns()),
            "end": self._stop_reason if self._closing else "split",
            "messages": json.dumps(writer.counts),
            "received": json.dumps(dict(self._file_received)),
            "gaps": json.dumps({topic: stats["gaps"] for topic, stats in seq.items()}),
            "seq": json.dumps(seq),
            "dropped": json.dumps(dict(file_dropped)),
            "rejected": json.dumps(rejected),
            "queue_capacity": str(self.options.queue_capacity),
            "queue_high_water": str(self._high_water),
        }
        if self._tap is not None:  # the tap's session totals: frames seen, and not decodable
            record["can_frames"] = str(self._tap.frames)
            record["can_rejected"] = json.dumps(self._tap.rejected)
        writer.add_metadata("recorder", record)
        self._written.update(writer.counts)
        if self._window is not None:
            writer.add_metadata("trigger", self._window.metadata())
        logger.debug("closing %s: %s", writer.path, record["messages"])
        fresh = SeqTracker()
        fresh.continue_from(self._file_seq)
        self._file_seq = fresh
        self._file_received = Counter()
        self._file_rejected = Counter()
        self._file_opened_ns = time.time_ns()

    def _process(self, item: _Item, sink: MessageSink) -> None:
        topic, payload, log_time, publish_time = item
        try:
            message: Any = messages.decode(self._classes[topic], payload)
        except MessageError as err:
            key = (topic, err.kind)
            if self._rejected[key] == 0:
                logger.warning(
                    "%s: rejected a payload (%s): %s; further ones are counted", topic, err.kind, err
                )
            self._rejected[key] += 1
            self._file_rejected[key] += 1
            return
        if isinstance(message, messages.CanFrame):
            sink.add(message, log_time_ns=log_time, publish_time_ns=publish_time, topic=topic)
        else:
            sink.add(message, log_time_ns=log_time, publish_time_ns=publish_time)
        self._received[topic] += 1
        self._file_received[topic] += 1
        if topic in SEQ_TOPICS:
            self._session_seq.observe(topic, message.seq)
            self._file_seq.observe(topic, message.seq)

    def _drain(self, sink: MessageSink, limit: int) -> int:
        queue = self._intake.queue
        size = len(queue)
        if size > self._high_water:
            self._high_water = size
        done = 0
        while queue and done < limit:
            self._process(queue.popleft(), sink)
            done += 1
        return done

    # -- the session side ---------------------------------------------------------------

    def _subscribe(self) -> list[zenoh.Subscriber[Any]]:
        subscribers = []
        try:
            for key in RECORDED_KEYS:
                expression = key_expr(self.options.bench, key)
                subscribers.append(
                    self.session.declare_subscriber(expression, self._intake.callback_for(key.topic))
                )
        except zenoh.ZError as err:
            for subscriber in subscribers:
                subscriber.undeclare()
            raise TransportError(f"cannot subscribe to bench {self.options.bench}: {err}") from err
        return subscribers

    def _open_tap(self, config: CanBusConfig) -> CanTap:
        """Listen on the bench's CAN bus: raw frames and decoded commands into the queue."""
        from afcbench.link.can_tap import CAN_FRAMES_TOPIC, CanTap

        put = self._intake.put
        command_topic = Key.COMMAND.topic

        def on_frame(frame: messages.CanFrame) -> None:
            put(CAN_FRAMES_TOPIC, messages.encode(frame), time.time_ns(), round(frame.timestamp * 1e9))

        def on_message(message: Any, last: messages.CanFrame) -> None:
            if isinstance(message, messages.PlantCommand):  # plant/state: mirrored on Zenoh
                put(command_topic, messages.encode(message), time.time_ns(), round(last.timestamp * 1e9))

        return CanTap(config, on_frame=on_frame, on_message=on_message)

    def run(
        self, stop_event: threading.Event, *, ready: Callable[[list[Path]], None] | None = None
    ) -> RecordingSummary:
        """Record until ``stop_event`` is set or ``duration_s`` has passed; finish the files.

        ``ready`` is called once the subscribers and the ``alive/recorder`` token are
        declared, with the path of the first file.
        """
        files, sink = self._open_files()
        started = time.monotonic()
        subscribers: list[zenoh.Subscriber[Any]] = []
        token = None
        try:
            subscribers = self._subscribe()
            if self.options.can_bus is not None:
                self._tap = self._open_tap(self.options.can_bus)
            token = declare_alive(self.session, self.options.bench, ROLE)
            logger.debug("recording bench %s into %s", self.options.bench, files.writer.path)
            if ready is not None:
                ready(list(files.paths))
            started = time.monotonic()
            deadline = None if self.options.duration_s is None else started + self.options.duration_s
            flush_every = self.options.flush_interval_s
            next_flush = started + flush_every
            while True:
                done = self._drain(sink, _DRAIN_BATCH)
                now = time.monotonic()
                if now >= next_flush:
                    files.flush()
                    next_flush = now + flush_every
                if deadline is not None and now >= deadline:
                    self._stop_reason = "duration"
                    break
                if stop_event.is_set():
                    break
                if not done:
                    stop_event.wait(_IDLE_WAIT_S)
        except OSError as err:  # a full disk, a removed folder
            raise RecordingError(f"cannot write {files.writer.path}: {err}") from err
        finally:
            if self._tap is not None:
                self._tap.close()
            _undeclare([*subscribers, *([token] if token is not None else [])])
            time.sleep(_UNDECLARE_SETTLE_S)  # a callback running at undeclare time finishes
            try:
                for _batch in range(self.options.queue_capacity // _DRAIN_BATCH + 2):  # bounded
                    if not self._drain(sink, _DRAIN_BATCH):
                        break
            finally:
                self._closing = True
                files.close()
        return self._summary(files, time.monotonic() - started)

    def _summary(self, files: SplitWriter, duration_s: float) -> RecordingSummary:
        dropped, not_put = self._intake.counts()
        rejected: dict[str, dict[str, int]] = {}
        for (topic, kind), count in sorted(self._rejected.items()):
            rejected.setdefault(topic, {})[kind] = count
        for topic, count in not_put.items():
            rejected.setdefault(topic, {})["delete"] = count
        return RecordingSummary(
            paths=list(files.paths),
            messages=dict(self._written),
            received=dict(self._received),
            gaps={topic: stats.gaps for topic, stats in self._session_seq.stats().items()},
            dropped=dict(dropped),
            rejected=rejected,
            duration_s=duration_s,
            stop_reason=self._stop_reason,
            trigger=None if self._window is None else self._window.metadata(),
        )

