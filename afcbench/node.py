"""What every bench process does the same way: a Zenoh session, a liveliness token,
publishers on its bench's keys, and a stop event set by SIGINT / SIGTERM.

A process (emulator, controller, dashboard, recorder) opens one :class:`BenchNode`
and shares its session for all its keys.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import signal
import threading
from collections.abc import Iterator
from pathlib import Path
from types import FrameType, TracebackType
from typing import Any, Self

import msgspec
import zenoh

from afcbench import messages
from afcbench.errors import TransportError
from afcbench.keys import DEFAULT_BENCH, Key, key_expr, validate_bench_id
from afcbench.zenoh_config import add_cli_arguments, open_session

__all__ = ["BenchNode", "add_node_arguments", "bench_id_argument", "add_lossless_argument", "add_realtime_arguments", "cpu_latency_argument", "stop_after", "stop_on_signals", "write_json"]

_log = logging.getLogger(__name__)


def add_node_arguments(parser: argparse.ArgumentParser) -> None:
    """``--bench`` and the zenoh options (shared by every bench process)."""
    parser.add_argument("--bench", default=DEFAULT_BENCH, type=bench_id_argument, metavar="ID",
                        help=f"bench id: keys live under afc/ID/ (default {DEFAULT_BENCH})")
    add_cli_arguments(parser)


def add_realtime_arguments(parser: argparse.ArgumentParser) -> None:
    """``--cpu`` and ``--fifo`` for a loop process (best effort, never required)."""
    group = parser.add_argument_group("real-time (best effort, never required)")
    group.add_argument("--cpu", type=int, default=None, help="pin the loop to this CPU")
    group.add_argument("--fifo", type=int, default=None, metavar="PRIORITY",
                       help="SCHED_FIFO priority 1-99 (needs the privilege; skipped with a warning otherwise)")
    group.add_argument("--cpu-dma-latency", type=cpu_latency_argument, default=None, metavar="US",
                       help="hold the CPUs' wake-up latency at US microseconds while running (0: idle CPUs poll; "
                            "/dev/cpu_dma_latency, needs root; skipped with a warning otherwise)")


def cpu_latency_argument(text: str) -> int:
    """``--cpu-dma-latency``: a whole number of microseconds, 0 or more."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number of microseconds") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"{value} us: the wake-up latency must be >= 0")
    return value


def add_lossless_argument(parser: argparse.ArgumentParser) -> None:
    """``--lossless`` for a loop process: what its publishers do when a subscriber is slow."""
    parser.add_argument("--lossless", action="store_true",
                        help="publish with block congestion control: every subscriber (recorder, dashboard, "
                             "tests) gets every message and the loop waits for a slow one; `afcbench up` sets "
                             "it with --clock lockstep. Default: drop, the loop never waits")


def stop_after(stop: threading.Event, seconds: float | None) -> None:
    """Set ``stop`` after ``seconds`` of wall time (nothing if None)."""
    if seconds is not None:
        timer = threading.Timer(seconds, stop.set)
        timer.daemon = True
        timer.start()


def write_json(path: Path | None, data: dict[str, Any]) -> None:
    """Write ``data`` as indented JSON to ``path`` (nothing if None)."""
    if path is not None:
        path.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")


def bench_id_argument(text: str) -> str:
    """argparse ``type=`` for a bench id: a clear usage error when it is not valid."""
    try:
        return validate_bench_id(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from err


@contextlib.contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[threading.Event]:
    """Set ``stop`` on SIGINT or SIGTERM inside the block (main thread only)."""

    def handler(signum: int, _frame: FrameType | None) -> None:
        _log.info("signal %d: stopping", signum)
        stop.set()

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


class BenchNode:
    """One process's presence on a bench: session, ``alive/<role>`` token, publishers."""

    def __init__(self, *, role: str, bench: str, config: zenoh.Config, lossless: bool = False) -> None:
        from afcbench.link.zenoh import declare_alive

        self.role = role
        self.lossless = lossless
        """publishers block for slow subscribers instead of dropping (lockstep)"""
        self.bench = validate_bench_id(bench)
        self.session = open_session(config)
        self._publishers: dict[Key, zenoh.Publisher] = {}
        try:
            self._token = declare_alive(self.session, self.bench, role)
        except Exception:
            self.session.close()
            raise

    def publisher(self, key: Key) -> zenoh.Publisher:
        from afcbench.link.zenoh import congestion_control

        publisher = self._publishers.get(key)
        if publisher is None:
            publisher = self._publishers[key] = self.session.declare_publisher(
                key_expr(self.bench, key),
                encoding=zenoh.Encoding.APPLICATION_JSON,
                express=True,
                congestion_control=congestion_control(lossless=self.lossless),
            )
        return publisher

    def put(self, message: msgspec.Struct) -> None:
        """Publish ``message`` on its key of this bench (never blocks on the network)."""
        key: Key = type(message)._key  # type: ignore[attr-defined]
        try:
            self.publisher(key).put(messages.encode(message))
        except zenoh.ZError as err:
            raise TransportError(f"cannot publish {key.value}: {err}") from err

    def close(self) -> None:
        for publisher in self._publishers.values():
            with contextlib.suppress(zenoh.ZError):
                publisher.undeclare()
        self._publishers.clear()
        with contextlib.suppress(zenoh.ZError):
            self._token.undeclare()
        self.session.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.close()


