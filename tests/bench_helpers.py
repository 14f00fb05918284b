"""Helpers for tests that run real bench processes over real Zenoh on loopback."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import zenoh

from afcbench import messages
from afcbench.keys import Key, key_expr
from afcbench.zenoh_config import make_config

ROOT = Path(__file__).resolve().parent.parent


class TelemetrySink:
    """A recording sink for ``simulate_run`` that keeps the telemetry messages."""

    def __init__(self) -> None:
        self.telemetry: list[Any] = []

    def add(self, message: Any, *, log_time_ns: int, publish_time_ns: int | None = None, run: str | None = None) -> None:
        if type(message).__name__ == "Telemetry":
            self.telemetry.append(message)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


class Proc:
    """A child process of a test: ``afcbench ...`` with its output in a log file."""

    def __init__(self, name: str, args: list[str], *, log_dir: Path) -> None:
        self.name = name
        self.log = log_dir / f"{name}.log"
        env = dict(os.environ)
        env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
        self._file = self.log.open("wb")
        self.process = subprocess.Popen(
            [sys.executable, "-m", "afcbench.cli", *args], stdout=self._file, stderr=subprocess.STDOUT,
            env=env, start_new_session=True,
        )

    @property
    def pid(self) -> int:
        return self.process.pid

    def output(self) -> str:
        self._file.flush()
        return self.log.read_text(errors="replace")

    def wait(self, timeout: float) -> int:
        return self.process.wait(timeout)

    def signal(self, sig: int) -> None:
        if self.process.poll() is None:
            self.process.send_signal(sig)

    def stop(self, timeout: float = 10.0) -> int:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self._file.close()
        return self.process.returncode


class Processes:
    """Every process a test starts; all are stopped at teardown, in reverse order."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.started: list[Proc] = []

    def start(self, name: str, *args: str) -> Proc:
        proc = Proc(name, list(args), log_dir=self.log_dir)
        self.started.append(proc)
        return proc

    def stop_all(self) -> None:
        for proc in reversed(self.started):
            proc.stop()


@contextlib.contextmanager
def client(port: int) -> Iterator[zenoh.Session]:
    session = zenoh.open(make_config(mode="client", connect=[endpoint(port)]))
    try:
        yield session
    finally:
        session.close()


class Collector:
    """Decodes every sample on one key of a bench into a list (thread-safe)."""

    def __init__(self, session: zenoh.Session, bench: str, key: Key) -> None:
        self.cls = messages.MESSAGE_OF_KEY[key]
        self.items: list[Any] = []
        self._lock = threading.Lock()
        self._subscriber = session.declare_subscriber(key_expr(bench, key), self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        message = messages.decode(self.cls, sample.payload.to_bytes())
        with self._lock:
            self.items.append(message)

    def snapshot(self) -> list[Any]:
        with self._lock:
            return list(self.items)

    def last(self) -> Any:
        with self._lock:
            return self.items[-1] if self.items else None

    def wait_for(self, predicate: Callable[[Any], bool], *, timeout: float) -> Any:
        """The first item (from now on or already there) matching ``predicate``."""
        deadline = time.monotonic() + timeout
        seen = 0
        while time.monotonic() < deadline:
            items = self.snapshot()
            for item in items[seen:]:
                if predicate(item):
                    return item
            seen = len(items)
            time.sleep(0.02)
        raise AssertionError(f"no {self.cls.__name__} matched within {timeout} s ({seen} seen)")

    def close(self) -> None:
        self._subscriber.undeclare()


def wait_until(predicate: Callable[[], bool], *, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def wait_for_port(port: int, *, timeout: float = 10.0) -> None:
    def listening() -> bool:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return True
        except OSError:
            return False

    wait_until(listening, timeout=timeout, what=f"a listener on port {port}")


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie still answers kill(0); read its state
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split()[2]
    except OSError:
        return False
    return state != "Z"
