"""Zenoh backends of the link, the supervisory keys and liveliness (SPEC §4).

Every object here uses a ``zenoh.Session`` owned by the caller (a process shares one
session for all its keys) and closes only what it declared.

Receiving is a subscriber *callback* that decodes, validates and stores the newest
message, then sets an Event the loop waits on (NOTES: as fast as a blocking ``recv``;
spinning on ``try_recv`` ruins the p99 on two cores). Publishers are ``express``
(no batching) with drop congestion control: a loop never blocks on the network.

``python -m afcbench.link.zenoh [--rate HZ] [--duration S]`` measures the state ->
command round trip through a router across two processes and prints JSON (see
:func:`main`).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

from afcbench import messages
from afcbench.errors import AfcbenchError, MessageError, TransportError
from afcbench.keys import DEFAULT_BENCH, PREFIX, Key, alive_key, key_expr, validate_bench_id
from afcbench.link.base import ControllerLink, PlantLink, RejectionCounter, _LinkBase
from afcbench.messages import FrictionPut, ParamsPut, PlantCommand, PlantState, ReferencePut
from afcbench.rt import DeadlineTimer, LatencyStats, gc_frozen
from afcbench.zenoh_config import Mode, make_config, open_session

__all__ = [
    "SUPERVISORY_KEYS",
    "SupervisoryChannel",
    "SupervisoryMessage",
    "ZenohControllerLink",
    "ZenohPlantLink",
    "congestion_control",
    "declare_alive",
    "declare_loop_publisher",
    "list_alive",
    "loop_callback",
    "publish_time_ns",
]

_log = logging.getLogger(__name__)

_JSON = zenoh.Encoding.APPLICATION_JSON
_ROLE_RE = re.compile(r"^[A-Za-z0-9_\-]+$")
SUPERVISORY_KEYS: tuple[Key, ...] = (Key.FRICTION, Key.PARAMS, Key.REFERENCE)
_SUPERVISORY_TYPES = (FrictionPut, ParamsPut, ReferencePut)


def congestion_control(*, lossless: bool) -> zenoh.CongestionControl:
    """Block for slow subscribers (``lossless``: lockstep, where a run must be complete and
    may wait for them) or drop (the real-time default: a loop never waits for an observer)."""
    return zenoh.CongestionControl.BLOCK if lossless else zenoh.CongestionControl.DROP


def declare_loop_publisher(session: zenoh.Session, key: str, *, lossless: bool = False) -> zenoh.Publisher:
    """A publisher of the loop's keys: express (no batching), real-time priority, drop
    congestion control unless ``lossless`` (:func:`congestion_control`)."""
    return session.declare_publisher(key, encoding=_JSON, express=True,
                                     congestion_control=congestion_control(lossless=lossless),
                                     priority=zenoh.Priority.REAL_TIME)


def loop_callback(function: Callable[[zenoh.Sample], None]) -> zenoh.handlers.Callback:
    """A subscriber callback run on zenoh's receiving thread itself (``indirect=False``),
    not handed to a Python thread of the binding first: one thread wake-up less per
    message. Measured (bench loop, same minutes): lockstep 3,016-3,350 steps/s against
    2,965-3,150; at 400 Hz p50 490-523 us against 559-590 us. For the loop's keys only,
    whose callbacks are short; zenoh's receiving thread waits while one runs."""
    return zenoh.handlers.Callback(function, indirect=False)


def publish_time_ns(sample: zenoh.Sample) -> int | None:
    """The sender's time of ``sample`` (Unix epoch, ns) when it carries a timestamp."""
    timestamp = sample.timestamp
    if timestamp is None:
        return None
    return timestamp.get_time_as_ntp64().as_nanos()


class _ZenohEnd:
    """The zenoh plumbing shared by both ends: one publisher, one callback subscriber."""

    def __init__(
        self, session: zenoh.Session, *, bench: str, send: Key, receive: Key, link: _LinkBase[Any, Any],
        lossless: bool = False,
    ) -> None:
        self._link = link
        try:
            self.publisher = declare_loop_publisher(session, key_expr(bench, send), lossless=lossless)
            self.subscriber = session.declare_subscriber(key_expr(bench, receive), loop_callback(self._on_sample))
        except zenoh.ZError as err:
            raise TransportError(f"cannot declare {send.value}/{receive.value} on bench {bench}: {err}") from err

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # Runs on zenoh's callback thread: decode, store, set the Event; nothing slow.
        try:
            if sample.kind != zenoh.SampleKind.PUT:  # a fresh object each time: `is` fails
                self._link._reject("delete", f"a {sample.kind} sample on {sample.key_expr}")
                return
            self._link._receive_payload(sample.payload.to_bytes())
        except Exception as err:  # never let a surprise kill zenoh's callback thread
            self._link._reject("internal", f"{type(err).__name__}: {err}")

    def put(self, payload: bytes) -> None:
        try:
            self.publisher.put(payload)
        except zenoh.ZError as err:
            raise TransportError(f"cannot publish on {self.publisher.key_expr}: {err}") from err

    @property
    def matching(self) -> bool:
        # NB: Publisher.matching_status is a MatchingStatus object (always truthy), not the
        # bool its type stub says.
        status: Any = self.publisher.matching_status
        return bool(status.matching)

    def undeclare(self) -> None:
        for entity in (self.subscriber, self.publisher):
            try:
                entity.undeclare()
            except zenoh.ZError as err:  # the session may already be closed
                _log.debug("undeclare %s: %s", entity, err)


class ZenohPlantLink(PlantLink):
    """The emulator's end over zenoh: puts ``plant/state``, subscribes ``plant/command``."""

    def __init__(self, session: zenoh.Session, *, bench: str = DEFAULT_BENCH, lossless: bool = False) -> None:
        super().__init__()
        self._end = _ZenohEnd(session, bench=bench, send=Key.STATE, receive=Key.COMMAND, link=self, lossless=lossless)

    def _transmit(self, message: PlantState) -> None:
        self._end.put(messages.encode(message))

    def _shutdown(self) -> None:
        self._end.undeclare()

    @property
    def peer_present(self) -> bool:
        """True when some subscriber of ``plant/state`` is reachable (a controller — or a
        recorder or dashboard: zenoh cannot tell which)."""
        return self._end.matching


class ZenohControllerLink(ControllerLink):
    """The controller's end over zenoh: puts ``plant/command``, subscribes ``plant/state``."""

    def __init__(self, session: zenoh.Session, *, bench: str = DEFAULT_BENCH, lossless: bool = False) -> None:
        super().__init__()
        self._end = _ZenohEnd(session, bench=bench, send=Key.COMMAND, receive=Key.STATE, link=self, lossless=lossless)

    def _transmit(self, message: PlantCommand) -> None:
        self._end.put(messages.encode(message))

    def _shutdown(self) -> None:
        self._end.undeclare()

    @property
    def peer_present(self) -> bool:
        """True when some subscriber of ``plant/command`` is reachable (an emulator — or a
        recorder: zenoh cannot tell which)."""
        return self._end.matching


SupervisoryMessage = FrictionPut | ParamsPut | ReferencePut


class SupervisoryChannel:
    """The supervisory keys of a bench: ``plant/friction``, ``controller/params``, ``reference``.

    Receiving: subscribes to ``keys`` (``keys=()`` for a put-only channel). Valid messages
    wait in a bounded queue until :meth:`drain`, which a loop calls once per sample; when
    nobody drains it the oldest is dropped and counted in ``dropped``. Order is arrival
    order per key: each key has its own subscriber and callback thread, so puts on two
    different keys may swap. With ``on_message``, messages are handed to it on zenoh's
    thread instead of being queued. Invalid payloads are counted in ``rejected`` by kind
    and logged once per kind.

    Sending: :meth:`put` validates the message as a receiver would, then puts it with
    *block* congestion control: an operator's friction change or parameter is rare and
    must not be lost (a dropped put was seen on a loaded 2-core host: the plant kept its
    old friction and the dashboard's slider snapped back); the sample streams drop instead.
    """

    def __init__(
        self,
        session: zenoh.Session,
        *,
        bench: str = DEFAULT_BENCH,
        keys: Iterable[Key] = SUPERVISORY_KEYS,
        capacity: int = 64,
        on_message: Callable[[Key, SupervisoryMessage], None] | None = None,
    ) -> None:
        if capacity <= 0:
            raise ValueError(f"capacity must be > 0, got {capacity}")
        self._session = session
        self._bench = validate_bench_id(bench)
        self._lock = threading.Lock()
        self._queue: deque[tuple[Key, SupervisoryMessage]] = deque(maxlen=capacity)
        self._on_message = on_message
        self._rejections = RejectionCounter(logger=_log, what=f"supervisory keys of {bench}")
        self.dropped = 0
        self.received = 0
        self._subscribers: list[zenoh.Subscriber[Any]] = []
        for key in keys:
            if key not in SUPERVISORY_KEYS:
                names = ", ".join(k.value for k in SUPERVISORY_KEYS)
                raise ValueError(f"{key.value} is not a supervisory key ({names})")
            self._subscribers.append(
                session.declare_subscriber(key_expr(bench, key), self._callback_for(key))
            )

    def _callback_for(self, key: Key) -> Callable[[zenoh.Sample], None]:
        cls = messages.MESSAGE_OF_KEY[key]

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                if sample.kind != zenoh.SampleKind.PUT:  # a fresh object each time: `is` fails
                    self._rejections.add("delete", f"a {sample.kind} sample on {sample.key_expr}")
                    return
                message = messages.decode(cls, sample.payload.to_bytes())
            except MessageError as err:
                self._rejections.add(err.kind, f"{key.value}: {err}")
                return
            except Exception as err:  # never let a surprise kill zenoh's callback thread
                self._rejections.add("internal", f"{key.value}: {type(err).__name__}: {err}")
                return
            self._deliver(key, message)

        return on_sample

    def _deliver(self, key: Key, message: SupervisoryMessage) -> None:
        with self._lock:
            self.received += 1
            if self._on_message is None:
                if len(self._queue) == self._queue.maxlen:
                    self.dropped += 1
                self._queue.append((key, message))
                return
        try:
            self._on_message(key, message)
        except Exception:  # a failing handler must not kill zenoh's callback thread
            _log.exception("supervisory handler failed on %s", key.value)

    def drain(self) -> list[tuple[Key, SupervisoryMessage]]:
        """Every message received since the last call, oldest first."""
        if not self._queue:
            return []
        with self._lock:
            items = list(self._queue)
            self._queue.clear()
        return items

    @property
    def rejected(self) -> dict[str, int]:
        return self._rejections.snapshot()

    def put(self, message: SupervisoryMessage) -> None:
        """Validate ``message`` as a receiver would, then put it on its key."""
        if not isinstance(message, _SUPERVISORY_TYPES):
            raise TypeError(f"not a supervisory message: {type(message).__name__}")
        payload = messages.encode(message)
        messages.decode(type(message), payload)  # raises MessageError naming the bad field
        key = type(message)._key
        try:
            self._session.put(key_expr(self._bench, key), payload, encoding=_JSON,
                              congestion_control=zenoh.CongestionControl.BLOCK)
        except zenoh.ZError as err:
            raise TransportError(f"cannot put {key.value}: {err}") from err

    def close(self) -> None:
        """Undeclare the subscribers (the session stays open)."""
        subscribers, self._subscribers = self._subscribers, []
        for subscriber in subscribers:
            try:
                subscriber.undeclare()
            except zenoh.ZError as err:
                _log.debug("undeclare %s: %s", subscriber, err)

    def __enter__(self) -> SupervisoryChannel:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def declare_alive(session: zenoh.Session, bench: str, role: str) -> zenoh.LivelinessToken:
    """Declare the liveliness token ``afc/<bench>/alive/<role>``; undeclare it (or close the
    session) to disappear."""
    if not _ROLE_RE.match(role):
        raise ValueError(f"role {role!r} is not valid: use letters, digits, '-' and '_' only")
    return session.liveliness().declare_token(alive_key(bench, role))


def list_alive(session: zenoh.Session, bench: str = "*", *, timeout_s: float = 1.0) -> dict[str, set[str]]:
    """The roles alive on each bench (``bench='*'``: every bench) as seen from ``session``."""
    if bench != "*":
        validate_bench_id(bench)
    alive: dict[str, set[str]] = {}
    replies = session.liveliness().get(f"{PREFIX}/{bench}/alive/*", timeout=timeout_s)
    for reply in replies:
        sample = reply.ok
        if sample is None:
            continue
        parts = str(sample.key_expr).split("/")
        if len(parts) == 4 and parts[0] == PREFIX and parts[2] == "alive":
            alive.setdefault(parts[1], set()).add(parts[3])
    return alive


# -- measurement: python -m afcbench.link.zenoh ------------------------------------------


def _echo(session: zenoh.Session, *, bench: str, stop: threading.Event) -> None:
    """The controller side of the measurement: answer every state with its seq."""
    with ZenohControllerLink(session, bench=bench) as link:
        while not stop.is_set():
            state = link.poll_state(0.2)
            if state is not None:
                link.publish_command(PlantCommand(t=state.t, u=0.0, seq=state.seq))


def _round_trips(session: zenoh.Session, *, bench: str, rate_hz: float, duration_s: float) -> dict[str, Any]:
    """The emulator side: publish a state each period; time every command that comes back.

    A command is timed against the send time of the state whose ``seq`` it echoes, also
    when it arrives in a later period (``late``); one overwritten by a newer command
    before the poll is lost to the statistics (``replaced``).
    """
    period_ns = round(1e9 / rate_hz)
    samples = round(duration_s * rate_hz)
    warmup = round(rate_hz / 2)
    total = warmup + samples
    sent_ns = [0] * total
    round_trip = LatencyStats(capacity=samples)
    lateness = LatencyStats(capacity=samples)
    late = 0
    with ZenohPlantLink(session, bench=bench) as link:
        deadline = time.monotonic() + 10.0
        while not link.peer_present:
            if time.monotonic() > deadline:
                raise TransportError("the echo process never subscribed to plant/state")
            time.sleep(0.01)
        time.sleep(0.2)
        timer = DeadlineTimer(period_ns)
        with gc_frozen():
            for seq in range(total):
                timer_lateness = timer.wait()
                sent_ns[seq] = time.monotonic_ns()
                link.publish_state(
                    PlantState(t=seq / rate_hz, position=0.0, velocity=0.0, friction_level=1.0,
                               friction_force=0.0, stuck=True, seq=seq)
                )
                if seq >= warmup:
                    lateness.add(timer_lateness)
                give_up = timer.next_deadline_ns - _POLL_MARGIN_NS
                while (remaining := give_up - time.monotonic_ns()) > 0:
                    command = link.poll_command(remaining / 1e9)
                    if command is None:
                        break
                    if command.seq >= warmup:
                        round_trip.add(time.monotonic_ns() - sent_ns[command.seq])
                        late += command.seq != seq
        counters = link.counters()
    rtt, late_summary = round_trip.summary(), lateness.summary()
    return {
        "rate_hz": rate_hz,
        "samples": samples,
        "answered": rtt.count,
        "late": late,
        "replaced": counters.replaced,
        "round_trip_p50_us": round(rtt.p50_us, 1),
        "round_trip_p99_us": round(rtt.p99_us, 1),
        "round_trip_p999_us": round(rtt.p999_us, 1),
        "round_trip_max_us": round(rtt.max_us, 1),
        "timer_lateness_p99_us": round(late_summary.p99_us, 1),
        "deadline_misses": timer.misses,
    }


_POLL_MARGIN_NS = 100_000
"""stop waiting for a command this long before the next state is due"""


def _wait_for_port(port: int, *, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise TransportError(f"the router did not listen on 127.0.0.1:{port} within {timeout_s} s") from None
            time.sleep(0.02)


def main(argv: list[str] | None = None) -> int:
    """Measure state -> command round trips through a router across two processes."""
    parser = argparse.ArgumentParser(prog="python -m afcbench.link.zenoh", description=main.__doc__)
    parser.add_argument("--rate", type=float, default=1000.0, help="samples per second (default 1000)")
    parser.add_argument("--duration", type=float, default=5.0, help="seconds measured (default 5)")
    parser.add_argument("--connect", default=None, metavar="ENDPOINT", help="use this router (default: start one)")
    parser.add_argument("--bench", default="rtt", help="bench id used for the measurement")
    parser.add_argument("--echo", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(name)s %(levelname)s %(message)s")

    if args.echo:
        stop = threading.Event()
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        with open_session(make_config(mode=Mode.CLIENT, connect=[args.connect])) as session:
            _echo(session, bench=args.bench, stop=stop)
        return 0

    children: list[subprocess.Popen[bytes]] = []
    try:
        endpoint = args.connect
        if endpoint is None:
            with socket.socket() as sock:
                sock.bind(("127.0.0.1", 0))
                endpoint = f"tcp/127.0.0.1:{sock.getsockname()[1]}"
            children.append(subprocess.Popen([sys.executable, "-m", "afcbench.router", "--listen", endpoint]))
            _wait_for_port(int(endpoint.rsplit(":", 1)[1]), timeout_s=10.0)
        children.append(
            subprocess.Popen([sys.executable, "-m", "afcbench.link.zenoh", "--echo", "--connect", endpoint,
                              "--bench", args.bench])
        )
        with open_session(make_config(mode=Mode.CLIENT, connect=[endpoint])) as session:
            result = _round_trips(session, bench=args.bench, rate_hz=args.rate, duration_s=args.duration)
        result["cpus"] = os.cpu_count()
        result["load_average_1min"] = os.getloadavg()[0]
        print(json.dumps(result))
    except AfcbenchError as err:
        print(f"python -m afcbench.link.zenoh: error: {err}", file=sys.stderr)
        return 1
    finally:
        for child in reversed(children):
            child.terminate()
            try:
                child.wait(timeout=5)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
