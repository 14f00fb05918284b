"""Shared fixtures: loopback ports, a zenoh router, client sessions, and leak checks.

Generic on purpose; add fixtures for other parts of the bench here. Everything binds
to 127.0.0.1 only, with multicast scouting off (afcbench.zenoh_config's defaults).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

if TYPE_CHECKING:
    import zenoh

LOOPBACK = "127.0.0.1"


# -- processes ------------------------------------------------------------------------


def _live_children(pid: int) -> dict[int, str]:
    """Direct children of ``pid`` that are not zombies: {pid: command line}."""
    children: dict[int, str] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            # "pid (comm) state ppid ..." — comm may contain spaces and parentheses
            state, ppid = stat.rsplit(")", 1)[1].split()[:2]
            if int(ppid) != pid or state == "Z":
                continue
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
        except (OSError, ValueError, IndexError):
            continue  # the process went away while we looked
        children[int(entry.name)] = cmdline
    return children


@pytest.fixture(autouse=True)
def no_leaked_children() -> Iterator[None]:
    """Fail a test that leaves child processes running (and kill them)."""
    before = set(_live_children(os.getpid()))
    yield
    deadline = time.monotonic() + 3.0
    while True:
        leaked = {pid: cmd for pid, cmd in _live_children(os.getpid()).items() if pid not in before}
        if not leaked or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    if leaked:
        for pid in leaked:
            try:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
            except (ProcessLookupError, ChildProcessError):
                pass
        pytest.fail(f"test left child processes running: {leaked}")


def stop_process(process: subprocess.Popen, *, timeout_s: float = 5.0) -> int:
    """Terminate ``process`` (SIGTERM, then SIGKILL) and reap it; return its exit code."""
    if process.poll() is None:
        process.terminate()
        try:
            return process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
    return process.wait()


# -- ports ------------------------------------------------------------------------------


def find_free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((LOOPBACK, 0))
        return int(sock.getsockname()[1])


def port_is_free(port: int) -> bool:
    """True when nothing listens on 127.0.0.1:``port`` (TIME_WAIT does not count)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((LOOPBACK, port))
        except OSError:
            return False
        return True


def wait_for_listener(port: int, *, timeout_s: float = 10.0) -> None:
    """Block until something accepts TCP connections on 127.0.0.1:``port``."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with socket.create_connection((LOOPBACK, port), timeout=0.2):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise TimeoutError(f"nothing listens on {LOOPBACK}:{port} after {timeout_s} s") from None
            time.sleep(0.02)


@pytest.fixture
def free_port() -> int:
    """A free loopback TCP port, chosen for this test."""
    return find_free_port()


@pytest.fixture
def free_port_factory() -> Callable[[], int]:
    """Call it for as many free loopback ports as a test needs."""
    return find_free_port


# -- zenoh ------------------------------------------------------------------------------


@dataclass(frozen=True)
class RouterHandle:
    endpoint: str
    """``tcp/127.0.0.1:PORT``"""
    port: int


@pytest.fixture
def zenoh_router(free_port: int) -> Iterator[RouterHandle]:
    """An ``afcbench.router`` running in this process (a thread) on a free loopback port.

    On teardown the router stops and the port must be free again.
    """
    from afcbench.router import run_router
    from afcbench.zenoh_config import Mode, make_config

    endpoint = f"tcp/{LOOPBACK}:{free_port}"
    stop = threading.Event()
    ready = threading.Event()
    failure: list[BaseException] = []

    def serve() -> None:
        try:
            run_router(make_config(mode=Mode.ROUTER, listen=[endpoint]), stop_event=stop, ready=lambda _s: ready.set())
        except BaseException as err:  # reported to the test below
            failure.append(err)
            ready.set()

    thread = threading.Thread(target=serve, name=f"router-{free_port}", daemon=True)
    thread.start()
    if not ready.wait(10.0) or failure:
        stop.set()
        raise RuntimeError(f"router on {endpoint} did not start: {failure}")
    try:
        yield RouterHandle(endpoint=endpoint, port=free_port)
    finally:
        stop.set()
        thread.join(10.0)
    if thread.is_alive():
        pytest.fail(f"router thread on {endpoint} did not stop")
    deadline = time.monotonic() + 3.0
    while not port_is_free(free_port):
        if time.monotonic() > deadline:
            pytest.fail(f"port {free_port} still in use after the router stopped")
        time.sleep(0.05)


@pytest.fixture
def router_process(free_port: int) -> Iterator[tuple[RouterHandle, subprocess.Popen]]:
    """``python -m afcbench.router`` as a child process on a free loopback port."""
    endpoint = f"tcp/{LOOPBACK}:{free_port}"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    process = subprocess.Popen(
        [sys.executable, "-m", "afcbench.router", "--listen", endpoint],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        wait_for_listener(free_port)
        yield RouterHandle(endpoint=endpoint, port=free_port), process
    finally:
        stop_process(process)
        if process.stderr is not None:
            process.stderr.close()


@pytest.fixture
def zenoh_session_factory(zenoh_router: RouterHandle) -> Iterator[Callable[[], zenoh.Session]]:
    """Open client sessions connected to ``zenoh_router``; all are closed on teardown."""
    from afcbench.zenoh_config import Mode, make_config, open_session

    sessions: list[zenoh.Session] = []

    def open_client() -> zenoh.Session:
        session = open_session(make_config(mode=Mode.CLIENT, connect=[zenoh_router.endpoint]))
        sessions.append(session)
        return session

    try:
        yield open_client
    finally:
        for session in reversed(sessions):
            session.close()


def wait_until(predicate: Callable[[], bool], *, timeout_s: float = 5.0, interval_s: float = 0.005) -> bool:
    """Poll ``predicate`` until it is true or ``timeout_s`` passes; return its last value."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return predicate()
        time.sleep(interval_s)
    return True
