"""Fixtures and helpers of the recorder's tests: a router per test on a free loopback
port, child processes stopped by PID at teardown, readers of what a file holds."""

from __future__ import annotations

import contextlib
import json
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

import pytest
import zenoh
from mcap.reader import make_reader

from afcbench.link.zenoh import list_alive
from afcbench.router import run_router
from afcbench.zenoh_config import make_config, open_session

ROOT = Path(__file__).resolve().parent.parent
PUBLISHER = ROOT / "tests" / "recording_publisher.py"
SEQ_TOPICS = ("/plant/state", "/plant/command", "/controller/telemetry")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def wait_until(predicate: Callable[[], bool], *, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


ROUTER_DROP_WAIT_US = 100_000
"""How long the tests' router waits for room in a link's queue before it drops a message.

zenoh's default, 1 ms, is missed now and then by the router's own threads on a busy 2-core
machine: the recorder and an independent subscriber beside it then miss exactly the same
``seq``s — a loss inside the router, before anything reaches the recorder (measured: 0-18
of 9,000 messages per run at the default; 0 in most runs with 20 ms, and a few under a
load average of 7). The recorder's own losses stay visible: its queue counts what it
drops, and the socket buffer in front of it holds far more than this wait of a bench."""


class Router:
    """A zenoh router in a thread of the test process, on its own free port."""

    def __init__(self, *, drop_wait_us: int = ROUTER_DROP_WAIT_US) -> None:
        self.drop_wait_us = drop_wait_us
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name=f"router-{self.port}", daemon=True)
        self._thread.start()
        if not self._ready.wait(10.0):
            raise AssertionError(f"router on {self.endpoint} did not start: {self._error}")

    def _run(self) -> None:
        try:
            config = make_config(mode="router", listen=[self.endpoint])
            config.insert_json5("transport/link/tx/queue/congestion_control/drop/wait_before_drop",
                                str(self.drop_wait_us))
            run_router(config, stop_event=self._stop, ready=lambda _session: self._ready.set())
        except BaseException as err:  # reported by __init__
            self._error = err
            self._ready.set()

    def session(self) -> zenoh.Session:
        return open_session(make_config(mode="client", connect=[self.endpoint]))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(10.0)


class Child:
    """A child process with its stdout and stderr in files; stopped by its PID."""

    def __init__(self, name: str, argv: list[str], *, log_dir: Path) -> None:
        self.name = name
        self.stdout_path = log_dir / f"{name}.out"
        self.stderr_path = log_dir / f"{name}.err"
        env = dict(os.environ)
        env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
        with open(self.stdout_path, "wb") as out, open(self.stderr_path, "wb") as err:
            self.process = subprocess.Popen(argv, stdout=out, stderr=err, cwd=ROOT, env=env,
                                            start_new_session=True)

    @property
    def pid(self) -> int:
        return self.process.pid

    def stdout(self) -> str:
        return self.stdout_path.read_text(errors="replace")

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def running(self) -> bool:
        return self.process.poll() is None

    def send(self, sig: int) -> None:
        if self.process.poll() is None:
            os.kill(self.process.pid, sig)

    def wait(self, timeout: float) -> int:
        try:
            return self.process.wait(timeout)
        except subprocess.TimeoutExpired as err:
            if self.name.startswith("recorder"):  # afcbench record dumps its threads on SIGUSR1
                os.kill(self.process.pid, signal.SIGUSR1)
                time.sleep(0.5)
            raise AssertionError(f"{self.name} still running after {timeout} s: {self.stderr()[-6000:]}") from err

    def stop(self, timeout: float = 10.0) -> int:
        if self.process.poll() is None:
            os.kill(self.process.pid, signal.SIGTERM)
            try:
                self.process.wait(timeout)
            except subprocess.TimeoutExpired:
                os.kill(self.process.pid, signal.SIGKILL)
                self.process.wait(5.0)
        return self.process.returncode

    def result(self) -> dict[str, Any]:
        """The JSON line the synthetic publisher prints at the end."""
        lines = [line for line in self.stdout().splitlines() if line.startswith("{")]
        if not lines:
            raise AssertionError(f"{self.name} printed no result: {self.stderr()[-2000:]}")
        result: dict[str, Any] = json.loads(lines[-1])
        return result


class Lab:
    """What one test starts: a router, client sessions and child processes, all ended at
    teardown (children by their PID, newest first)."""

    def __init__(self, tmp_path: Path) -> None:
        self.tmp_path = tmp_path
        self.router = Router()
        self.endpoint = self.router.endpoint
        self.children: list[Child] = []
        self.sessions: list[zenoh.Session] = []

    def session(self) -> zenoh.Session:
        session = self.router.session()
        self.sessions.append(session)
        return session

    def start(self, name: str, argv: list[str]) -> Child:
        child = Child(name, argv, log_dir=self.tmp_path)
        self.children.append(child)
        return child

    def afcbench(self, name: str, *args: str) -> Child:
        return self.start(name, [sys.executable, "-m", "afcbench.cli", *args])

    def recorder(self, bench: str, out: Path, *args: str, name: str = "recorder") -> Child:
        """``afcbench record`` on ``bench``, returned once its ``alive/recorder`` token shows."""
        child = self.afcbench(name, "record", "--bench", bench, "--out", str(out), "--connect", self.endpoint, *args)
        self.wait_alive(bench, "recorder", child=child)
        return child

    def publisher(self, bench: str, samples: int, *args: str, name: str = "publisher") -> Child:
        return self.start(name, [sys.executable, str(PUBLISHER), "--connect", self.endpoint, "--bench", bench,
                                 "--samples", str(samples), *args])

    def wait_alive(self, bench: str, role: str, *, child: Child | None = None, timeout: float = 15.0) -> None:
        session = self.sessions[0] if self.sessions else self.session()

        def alive() -> bool:
            if child is not None and not child.running():
                raise AssertionError(f"{child.name} exited: {child.stderr()[-2000:]}")
            return role in list_alive(session, bench, timeout_s=0.5).get(bench, set())

        wait_until(alive, timeout=timeout, what=f"alive/{role} on {bench}")

    def close(self) -> None:
        for child in reversed(self.children):
            child.stop()
        for session in self.sessions:
            with contextlib.suppress(Exception):
                session.close()
        self.router.close()


@pytest.fixture
def lab(tmp_path: Path) -> Iterator[Lab]:
    laboratory = Lab(tmp_path)
    try:
        yield laboratory
    finally:
        laboratory.close()


def mcap_contents(path: Path) -> dict[str, Any]:
    """What ``mcap``'s own (indexed) reader finds: per topic the decoded messages with
    their times, the schema of each topic, the metadata records and the summary."""
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        topics: dict[str, list[dict[str, Any]]] = {}
        schemas: dict[str, tuple[str, str, dict[str, Any]]] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            topics.setdefault(channel.topic, []).append(
                {"log_time": message.log_time, "publish_time": message.publish_time,
                 "data": json.loads(message.data)}
            )
            if schema is not None:
                schemas[channel.topic] = (schema.name, schema.encoding, json.loads(schema.data))
        metadata = {record.name: dict(record.metadata) for record in reader.iter_metadata()}
    return {"summary": summary, "topics": topics, "schemas": schemas, "metadata": metadata}


def recorder_stats(metadata: dict[str, dict[str, str]]) -> dict[str, Any]:
    """The ``recorder`` metadata record with its JSON values decoded."""
    record = metadata["recorder"]
    return {key: json.loads(value) if key in ("messages", "received", "gaps", "seq", "dropped", "rejected")
            else value for key, value in record.items()}
