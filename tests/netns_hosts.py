"""Hosts made of network namespaces for multi-host tests, and the probe processes run in them.

:class:`NetnsHosts` creates namespaces (each with its own ``lo`` up) joined by veth pairs,
with addresses of the test's choosing on those links only — always inside
``10.213.0.0/16`` and never in the root namespace — runs processes inside them, and on
exit kills what it started (by PID) and deletes the namespaces (which deletes their
veths), also after a failure. Needs root; :func:`netns_unavailable` says why not.

``python -m tests.netns_hosts listen|put ...`` is a small zenoh client run *inside* a
namespace by a test: ``listen`` writes every sample of some keys to a JSON-lines file for a
bounded time; ``put`` puts a payload a bounded number of times.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Self

from tests.bench_helpers import Proc

ROOT = Path(__file__).resolve().parent.parent
TEST_NETWORK = ipaddress.IPv4Network("10.213.0.0/16")
"""Every address a test puts on a veth lies here, inside the test's own namespaces."""


def netns_unavailable() -> str | None:
    """Why namespaces cannot be used here (``None`` when they can)."""
    if os.geteuid() != 0:
        return "network namespaces need root (ip netns add); CI runs these tests as root"
    if shutil.which("ip") is None:
        return "the ip command (iproute2) is not installed"
    name = f"afcprobe{secrets.token_hex(3)}"
    made = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True, check=False)
    if made.returncode != 0:
        return f"ip netns add fails here: {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "delete", name], capture_output=True, check=False)
    return None


def _ip(*args: str) -> None:
    result = subprocess.run(["ip", *args], capture_output=True, text=True, check=False, timeout=30)
    if result.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {result.stderr.strip()}")


@dataclass
class _Link:
    a: str
    b: str
    device_a: str
    device_b: str


class NetnsProcess(Proc):
    """A process started inside a namespace (``ip netns exec`` execs it: same PID); its
    output goes to ``log``. Waits, signals and stops like :class:`tests.bench_helpers.Proc`."""

    def __init__(self, host: str, name: str, argv: Sequence[str], *, namespace: str, log_dir: Path,
                 cwd: Path | None) -> None:
        # Not Proc.__init__, which starts afcbench on this host.
        self.host = host
        self.name = name
        self.log = log_dir / f"{host}-{name}.log"
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
        self._file = self.log.open("wb")
        self.process = subprocess.Popen(
            ["ip", "netns", "exec", namespace, *argv],
            stdout=self._file, stderr=subprocess.STDOUT, env=env, cwd=cwd, start_new_session=True,
        )


class NetnsHosts:
    """Namespaces named by host; use as a context manager (teardown even on failure)."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self._tag = secrets.token_hex(2)
        self.namespaces: dict[str, str] = {}
        self._links: list[_Link] = []
        self.processes: list[NetnsProcess] = []

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def add_host(self, host: str) -> str:
        """Create the namespace of ``host`` with its loopback up; return the namespace's name."""
        namespace = f"afc{self._tag}{host}"
        _ip("netns", "add", namespace)
        self.namespaces[host] = namespace
        _ip("-n", namespace, "link", "set", "lo", "up")
        return namespace

    def link(self, a: str, b: str, *, address_a: str, address_b: str) -> None:
        """A veth pair between hosts ``a`` and ``b``, with ``address_a`` / ``address_b``
        (CIDR, inside :data:`TEST_NETWORK`) on its two ends."""
        for address in (address_a, address_b):
            network = ipaddress.ip_interface(address).network
            if not (isinstance(network, ipaddress.IPv4Network) and network.subnet_of(TEST_NETWORK)):
                raise ValueError(f"{address} is outside the test network {TEST_NETWORK}")
        index = len(self._links)
        device_a, device_b = f"v{self._tag}{index}a", f"v{self._tag}{index}b"
        # Created directly inside the two namespaces: the root namespace never sees them.
        _ip("link", "add", device_a, "netns", self.namespaces[a], "type", "veth",
            "peer", "name", device_b, "netns", self.namespaces[b])
        for host, device, address in ((a, device_a, address_a), (b, device_b, address_b)):
            _ip("-n", self.namespaces[host], "addr", "add", address, "dev", device)
            _ip("-n", self.namespaces[host], "link", "set", device, "up")
        self._links.append(_Link(a, b, device_a, device_b))

    def set_link(self, a: str, b: str, *, up: bool) -> None:
        """Bring the link between ``a`` and ``b`` down (cut) or up again, on ``a``'s end."""
        for link in self._links:
            if {link.a, link.b} == {a, b}:
                host, device = (link.a, link.device_a) if link.a == a else (link.b, link.device_b)
                _ip("-n", self.namespaces[host], "link", "set", device, "up" if up else "down")
                return
        raise KeyError(f"no link between {a} and {b}")

    def run(self, host: str, name: str, argv: Sequence[str], *, cwd: Path | None = None) -> NetnsProcess:
        """Start ``argv`` inside ``host``'s namespace."""
        started = NetnsProcess(host, name, argv, namespace=self.namespaces[host], log_dir=self.log_dir, cwd=cwd)
        self.processes.append(started)
        return started

    def afcbench(self, host: str, name: str, *args: str, cwd: Path | None = None) -> NetnsProcess:
        """``afcbench ARGS...`` inside ``host``."""
        return self.run(host, name, [sys.executable, "-m", "afcbench.cli", *args], cwd=cwd)

    def probe(self, host: str, name: str, *args: str, cwd: Path | None = None) -> NetnsProcess:
        """``python -m tests.netns_hosts ARGS...`` inside ``host``."""
        return self.run(host, name, [sys.executable, "-m", "tests.netns_hosts", *args], cwd=cwd)

    def close(self) -> None:
        for started in reversed(self.processes):
            started.stop()
        errors = []
        for namespace in self.namespaces.values():
            try:
                _ip("netns", "delete", namespace)
            except RuntimeError as err:
                errors.append(str(err))
        self.namespaces.clear()
        if errors:
            raise RuntimeError("; ".join(errors))


def existing_test_namespaces() -> list[str]:
    """Every network namespace present now (a teardown check)."""
    listing = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, check=True).stdout
    return [line.split()[0] for line in listing.splitlines() if line.strip()]


# -- reading what a probe wrote -------------------------------------------------------


def read_samples(path: Path) -> list[dict[str, Any]]:
    """The samples a ``listen`` probe has written so far (complete lines only)."""
    if not path.exists():
        return []
    samples = []
    for line in path.read_text().splitlines():
        try:
            samples.append(json.loads(line))
        except json.JSONDecodeError:
            break  # the line being written
    return samples


def wait_for_sample(path: Path, predicate: Callable[[dict[str, Any]], bool], *, timeout: float,
                    what: str, after: int = 0) -> dict[str, Any]:
    """The first sample in ``path`` matching ``predicate``, polling until ``timeout``;
    with ``after``, only the samples written after the first ``after`` ones."""
    deadline = time.monotonic() + timeout
    while True:
        for sample in read_samples(path)[after:]:
            if predicate(sample):
                return sample
        if time.monotonic() > deadline:
            raise AssertionError(f"no sample {what} within {timeout} s ({len(read_samples(path))} read from {path})")
        time.sleep(0.1)


# -- the probe: python -m tests.netns_hosts -------------------------------------------


def _session(args: argparse.Namespace) -> Any:
    """A client session; retried for ``--wait`` seconds, as the router may not listen yet."""
    sys.path.insert(0, str(ROOT))
    from afcbench.errors import TransportError
    from afcbench.zenoh_config import Mode, make_config, open_session

    deadline = time.monotonic() + args.wait
    while True:
        try:
            return open_session(make_config(mode=Mode.CLIENT, connect=args.connect, config_file=args.zenoh_config))
        except TransportError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.25)


def _listen(args: argparse.Namespace) -> int:
    lock = threading.Lock()
    with open(args.out, "a", encoding="utf-8") as out, _session(args) as session:
        def on_sample(sample: Any) -> None:
            try:
                payload = json.loads(sample.payload.to_bytes())
            except ValueError:
                payload = None
            with lock:
                out.write(json.dumps({"key": str(sample.key_expr), "payload": payload}) + "\n")
                out.flush()

        subscribers = [session.declare_subscriber(key, on_sample) for key in args.key]
        stop = threading.Event()
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        stop.wait(args.duration)
        for subscriber in subscribers:
            subscriber.undeclare()
    return 0


def _put(args: argparse.Namespace) -> int:
    with _session(args) as session:
        time.sleep(args.settle)
        for _ in range(args.count):
            for key, payload in zip(args.key, args.payload, strict=True):
                session.put(key, payload.encode())
            time.sleep(args.interval)
        time.sleep(args.settle)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.netns_hosts", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    for name in ("listen", "put"):
        sub = commands.add_parser(name)
        sub.add_argument("--zenoh-config", default=None)
        sub.add_argument("--connect", action="append", default=None)
        sub.add_argument("--key", action="append", required=True)
        sub.add_argument("--wait", type=float, default=30.0, help="retry connecting for S seconds")
    listen = commands.choices["listen"]
    listen.add_argument("--out", required=True, type=Path)
    listen.add_argument("--duration", type=float, default=60.0, help="stop after S seconds at the latest")
    put = commands.choices["put"]
    put.add_argument("--payload", action="append", required=True, help="one per --key, in order")
    put.add_argument("--count", type=int, default=10)
    put.add_argument("--interval", type=float, default=0.05)
    put.add_argument("--settle", type=float, default=0.5, help="seconds to wait before and after the puts")
    args = parser.parse_args(argv)
    if args.command == "listen":
        return _listen(args)
    if not 0 < args.count <= 1000:
        parser.error("--count must be in 1..1000")
    return _put(args)


if __name__ == "__main__":
    raise SystemExit(main())
