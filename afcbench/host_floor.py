"""The floor under a loop's timing: what this host and transport give a loop that does no
work (``afcbench bench host``, ``afcbench bench loop --floor``).

Two measurements, each with the bench's own parts and nothing of the loop's work:

- **timer**: wake-ups on an absolute grid at the loop's rate, with the emulator's own
  timer (:class:`~afcbench.rt.DeadlineTimer` on a :class:`~afcbench.rt.WallClock`:
  sleep, then spin) under the same scheduling policy, the garbage collector frozen. A
  wake-up more than one period late is a deadline the emulator would miss even if it
  did nothing else. The host's steal time over the run (``/proc/stat``) says how much
  of it the hypervisor took.
- **round trip**: the loop's transport carrying a message and its answer between two
  processes, with no plant, no compensator and no validation: two Zenoh peers on a
  direct link (as the loop's ``--loop-endpoint``), or the DBC's state frames one way and
  command frames back on the CAN bus (:class:`~afcbench.link.can.CanBusEnd`, the links'
  own reader). *Paced* at the loop's rate it gives the latency as the emulator measures
  it (sent, answer received); *free-running* (each answer sends the next message at
  once, as lockstep does) gives the round trips per second: the ceiling of lockstep.

A loop's figures cannot beat these: a target below the floor is out of reach on this
host whatever the loop's code (:func:`floor_verdict`).

The pinging end runs in the calling process; the answering end is this module run as a
program (``python -m afcbench.host_floor echo ...``), which exits by itself after its
``--lifetime``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from afcbench.rt import NS_PER_S, DeadlineTimer, LatencyStats, WallClock, gc_frozen, try_realtime

__all__ = ["RoundTripEnd", "floor_verdict", "free_round_trips", "paced_round_trips", "steal_ms", "timer_floor"]

_KEY_PING = "afcbench-floor/ping"
_KEY_PONG = "afcbench-floor/pong"
_SEQ_BYTES = 4
_ANSWER_TIMEOUT_S = 10.0
_PROBE = 2**31


def steal_ms() -> float | None:
    """The host's total steal time so far, ms (``/proc/stat``), or None where unknown."""
    try:
        with open("/proc/stat", encoding="ascii") as stat:
            fields = stat.readline().split()
        return 1000.0 * int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def _percentiles(stats: LatencyStats, prefix: str) -> dict[str, float]:
    summary = stats.summary()
    return {f"{prefix}_p50_us": round(summary.p50_us, 1), f"{prefix}_p99_us": round(summary.p99_us, 1),
            f"{prefix}_p999_us": round(summary.p999_us, 1), f"{prefix}_max_us": round(summary.max_us, 1)}


def timer_floor(*, rate_hz: float, duration_s: float) -> dict[str, Any]:
    """Wake-ups of the emulator's timer at ``rate_hz`` for ``duration_s``, doing nothing else."""
    period_ns = round(NS_PER_S / rate_hz)
    wakeups = max(1, round(duration_s * rate_hz))
    stats = LatencyStats(capacity=wakeups)
    steal_before = steal_ms()
    with gc_frozen():
        timer = DeadlineTimer(period_ns, clock=WallClock())
        for _ in range(wakeups):
            stats.add(timer.wait())
    steal_after = steal_ms()
    late = int(timer.misses + timer.skipped)
    return {
        "wakeups": wakeups,
        **_percentiles(stats, "late"),
        "late_over_period": late,
        "late_over_period_ratio": round(late / wakeups, 6),
        "steal_ms": None if steal_before is None or steal_after is None else round(steal_after - steal_before, 1),
    }


# -- round trips -----------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class RoundTripEnd:
    """Which transport a round trip uses, and how its two ends find each other."""

    transport: str
    """``zenoh`` or ``can``"""
    endpoint: str | None = None
    """zenoh: the direct link's endpoint (the answering end listens, the pinging end connects)"""
    can_interface: str | None = None
    can_channel: str | None = None

    def words(self) -> list[str]:
        words = ["--transport", self.transport]
        if self.endpoint is not None:
            words += ["--endpoint", self.endpoint]
        if self.can_interface is not None:
            words += ["--can-interface", self.can_interface]
        if self.can_channel is not None:
            words += ["--can-channel", self.can_channel]
        return words

    @property
    def path(self) -> str:
        return "can bus" if self.transport == "can" else "direct peer-to-peer"


class _Wire:
    """One end of the round trip: ``send(seq)`` and an ``on_answer(seq)`` hook, over zenoh
    or CAN; closed with :meth:`close`."""

    def __init__(self, end: RoundTripEnd, *, answering: bool, on_message: Callable[[int], None]) -> None:
        self._closers: list[Callable[[], None]] = []
        self._on_message = on_message
        if end.transport == "zenoh":
            self.send = self._open_zenoh(end, answering=answering)
        elif end.transport == "can":
            self.send = self._open_can(end, answering=answering)
        else:
            raise ValueError(f"transport {end.transport!r} is not zenoh or can")

    def _open_zenoh(self, end: RoundTripEnd, *, answering: bool) -> Callable[[int], None]:
        from afcbench.link.zenoh import declare_loop_publisher, loop_callback
        from afcbench.zenoh_config import Mode, make_config, open_session

        if end.endpoint is None:
            raise ValueError("a zenoh round trip needs the direct link's endpoint")
        config = make_config(mode=Mode.PEER, connect=[] if answering else [end.endpoint],
                             listen=[end.endpoint] if answering else [])
        session = open_session(config)
        self._closers.append(session.close)
        sends, receives = (_KEY_PONG, _KEY_PING) if answering else (_KEY_PING, _KEY_PONG)
        publisher = declare_loop_publisher(session, sends)  # as the loop's own (drop: wall clock)
        on_message = self._on_message
        session.declare_subscriber(receives, loop_callback(
            lambda sample: on_message(int.from_bytes(sample.payload.to_bytes()[:_SEQ_BYTES], "little"))))
        put = publisher.put
        return lambda seq: put(seq.to_bytes(_SEQ_BYTES, "little") + bytes(60))  # 64 B, about a state's JSON

    def _open_can(self, end: RoundTripEnd, *, answering: bool) -> Callable[[int], None]:
        from afcbench.link.can import CanBusConfig, CanBusEnd
        from afcbench.link.can_codec import CanCodec

        codec = CanCodec()
        sends, receives = (codec.command, codec.state) if answering else (codec.state, codec.command)
        first, last, own = receives.ids[0], receives.ids[-1], frozenset(sends.ids)
        frames = [(frame_id, bytes(8)) for frame_id in sends.ids]
        seq_of_message = [0]
        on_message = self._on_message

        def on_frame(message: Any) -> None:
            frame_id = message.arbitration_id
            if frame_id in own:
                return  # udp_multicast's echo of our own frames
            if frame_id == first:
                seq_of_message[0] = int.from_bytes(message.data[:_SEQ_BYTES], "little")
            elif frame_id == last:
                on_message(seq_of_message[0])

        bus = CanBusEnd(CanBusConfig.of(end.can_interface or "udp_multicast", end.can_channel),
                        on_frame=on_frame, on_fault=lambda _kind, _detail: None, name="floor")
        self._closers.append(bus.close)
        send = bus.send

        def send_seq(seq: int) -> None:
            frames[0] = (frames[0][0], seq.to_bytes(_SEQ_BYTES, "little") + bytes(8 - _SEQ_BYTES))
            send(frames)

        return send_seq

    def close(self) -> None:
        for close in reversed(self._closers):
            with contextlib.suppress(Exception):
                close()


@contextlib.contextmanager
def _answering_end(end: RoundTripEnd, *, fifo: int | None, lifetime_s: float) -> Iterator[subprocess.Popen[bytes]]:
    command = [sys.executable, "-m", "afcbench.host_floor", "echo", *end.words(), "--lifetime", repr(lifetime_s),
               *(["--fifo", str(fifo)] if fifo is not None else [])]
    process = subprocess.Popen(command)
    try:
        yield process
    finally:
        if process.poll() is None:
            process.terminate()
        try:
            process.wait(10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(10)


class _Pinger:
    """The pinging end with its answering end (a child process): ``wire`` once both are
    linked (probe messages until the first answer comes back)."""

    def __init__(self, end: RoundTripEnd, *, fifo: int | None, lifetime_s: float,
                 on_answer: Callable[[int, int], None]) -> None:
        self._end, self._fifo, self._lifetime_s = end, fifo, lifetime_s
        self._on_answer = on_answer
        self._linked = threading.Event()
        self.wire: _Wire | None = None

    def _received(self, seq: int) -> None:
        received = time.monotonic_ns()
        if seq == _PROBE:
            self._linked.set()
        elif self._linked.is_set():
            self._on_answer(seq, received)

    @contextlib.contextmanager
    def linked(self) -> Iterator[_Wire]:
        with _answering_end(self._end, fifo=self._fifo, lifetime_s=self._lifetime_s) as echo:
            wire = self.wire = _Wire(self._end, answering=False, on_message=self._received)
            try:
                deadline = time.monotonic() + _ANSWER_TIMEOUT_S
                while not self._linked.wait(0.01):
                    if time.monotonic() > deadline or echo.poll() is not None:
                        raise TimeoutError(f"no answer over {self._end.path} within {_ANSWER_TIMEOUT_S:.0f} s")
                    wire.send(_PROBE)
                time.sleep(0.2)  # answers to the other probes come in now
                if self._fifo is not None:
                    try_realtime(fifo_priority=self._fifo)
                yield wire
            finally:
                wire.close()


def paced_round_trips(end: RoundTripEnd, *, rate_hz: float, duration_s: float, fifo: int | None) -> dict[str, Any]:
    """A message every period at ``rate_hz`` for ``duration_s`` (the emulator's timer), each
    timed until its answer is back, as the emulator times a state until its command."""
    period_ns = round(NS_PER_S / rate_hz)
    count = max(1, round(duration_s * rate_hz))
    sent_ns = [0] * count
    answered = [False] * count
    stats = LatencyStats(capacity=count)

    def on_answer(seq: int, received_ns: int) -> None:
        if 0 <= seq < count and not answered[seq]:
            answered[seq] = True
            stats.add(received_ns - sent_ns[seq])

    pinger = _Pinger(end, fifo=fifo, lifetime_s=duration_s + 60, on_answer=on_answer)
    with pinger.linked() as wire, gc_frozen():
        timer = DeadlineTimer(period_ns, clock=WallClock())
        for seq in range(count):
            timer.wait()
            sent_ns[seq] = time.monotonic_ns()
            wire.send(seq)
        time.sleep(0.1)  # the last answers
    unanswered = answered.count(False)
    over = int((stats.values_ns() > period_ns).sum()) + unanswered
    return {"transport": end.transport, "path": end.path, "sched_fifo": fifo, "sent": count,
            "answered": count - unanswered, **_percentiles(stats, "latency"), "over_period": over,
            "over_period_ratio": round(over / count, 6)}


def free_round_trips(end: RoundTripEnd, *, duration_s: float) -> dict[str, Any]:
    """Round trips for ``duration_s``, each answer sending the next message at once from the
    receiving thread (as lockstep does, under lockstep's scheduling: no SCHED_FIFO)."""
    done = [0]
    running = threading.Event()

    def on_answer(seq: int, _received_ns: int) -> None:
        if running.is_set() and pinger.wire is not None:
            done[0] += 1
            pinger.wire.send(seq + 1)

    pinger = _Pinger(end, fifo=None, lifetime_s=duration_s + 60, on_answer=on_answer)
    with pinger.linked() as wire, gc_frozen():
        running.set()
        started = time.monotonic_ns()
        wire.send(0)
        time.sleep(duration_s)
        running.clear()
        elapsed_s = (time.monotonic_ns() - started) / NS_PER_S
    return {"transport": end.transport, "path": end.path, "round_trips": done[0],
            "round_trips_per_s": round(done[0] / elapsed_s, 1)}


# -- verdict ---------------------------------------------------------------------------------


def floor_verdict(*, clock: str, rate_hz: float, p99_limit_us: float, miss_limit: float | None,
                  lockstep_target: float, floor: dict[str, Any]) -> tuple[bool, list[str]]:
    """Whether a target can be met above this floor, and why not.

    ``miss_limit`` is the largest miss ratio allowed (0 for "no miss"); lockstep looks at
    the free-running round trips only.
    """
    reasons: list[str] = []
    if clock == "lockstep":
        free = floor["free_round_trips"]
        if free["round_trips_per_s"] < lockstep_target:
            reasons.append(f"bare {free['path']} round trips run at {free['round_trips_per_s']:,.0f}/s, below the "
                           f"{lockstep_target:,.0f} steps/s target, before any loop work")
        return not reasons, reasons
    timer, paced = floor["timer"], floor["paced_round_trips"]
    if paced["latency_p99_us"] > p99_limit_us:
        reasons.append(f"a bare {paced['path']} round trip has p99 {paced['latency_p99_us']:.0f} us, above the "
                       f"{p99_limit_us:.0f} us target, before any loop work")
    if miss_limit is not None:
        for what, ratio, count in (("the emulator's timer alone woke more than one period late",
                                    timer["late_over_period_ratio"], timer["late_over_period"]),
                                   (f"a bare {paced['path']} round trip took longer than one period",
                                    paced["over_period_ratio"], paced["over_period"])):
            if ratio > miss_limit:
                reasons.append(f"{what} {count} times ({100 * ratio:.3f} %) at {rate_hz:g} Hz, over the "
                               f"allowed {100 * miss_limit:g} %")
    return not reasons, reasons


# -- the answering end, as a program -------------------------------------------------------


def _echo(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m afcbench.host_floor echo")
    parser.add_argument("--transport", choices=["zenoh", "can"], required=True)
    parser.add_argument("--endpoint")
    parser.add_argument("--can-interface")
    parser.add_argument("--can-channel")
    parser.add_argument("--fifo", type=int)
    parser.add_argument("--lifetime", type=float, required=True, help="exit after this many seconds")
    args = parser.parse_args(argv)
    end = RoundTripEnd(transport=args.transport, endpoint=args.endpoint, can_interface=args.can_interface,
                       can_channel=args.can_channel)
    wire: _Wire | None = None

    def answer(seq: int) -> None:
        if wire is not None:
            wire.send(seq)

    wire = _Wire(end, answering=True, on_message=answer)
    if args.fifo is not None:
        try_realtime(fifo_priority=args.fifo)
    try:
        time.sleep(args.lifetime)
    except KeyboardInterrupt:
        pass
    finally:
        wire.close()
    return 0


if __name__ == "__main__":
    if sys.argv[1:2] != ["echo"]:
        sys.exit("usage: python -m afcbench.host_floor echo --transport zenoh|can ... --lifetime S")
    import signal

    def _stop(_signum: int, _frame: Any) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _stop)
    sys.exit(_echo(sys.argv[2:]))
