"""A network namespace where python-can's udp_multicast may run (NOTES: "Kernel and network").

Builds on :class:`tests.netns_hosts.NetnsHosts` (which creates namespaces, runs processes
inside them and on exit kills what it started, by PID, and deletes the namespaces) and
adds what CAN over multicast needs: ``lo`` with multicast on and the route
``239.0.0.0/8 dev lo``, so the bus's traffic stays on that namespace's loopback and never
reaches the host's network. Needs root; :func:`skip_unless_netns` skips with the reason.
"""

from __future__ import annotations

import contextlib
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.netns_hosts import NetnsHosts, existing_test_namespaces, netns_unavailable

__all__ = ["MulticastHost", "multicast_host", "skip_unless_netns"]

MULTICAST_ROUTE = "239.0.0.0/8"


def skip_unless_netns() -> None:
    reason = netns_unavailable()
    if reason is not None:
        pytest.skip(reason)


def _ip(namespace: str, *args: str) -> None:
    result = subprocess.run(["ip", "-n", namespace, *args], capture_output=True, text=True, timeout=20)
    if result.returncode != 0:
        raise RuntimeError(f"ip -n {namespace} {' '.join(args)}: {result.stderr.strip()}")


class MulticastHost:
    """One namespace of ``hosts`` whose loopback carries multicast (the CAN bus)."""

    def __init__(self, hosts: NetnsHosts, host: str) -> None:
        self.hosts = hosts
        self.host = host
        self.namespace = hosts.add_host(host)
        self.bus_up()

    def bus_up(self) -> None:
        """lo up, multicast on, the multicast route (again after :meth:`bus_down`)."""
        _ip(self.namespace, "link", "set", "lo", "up")
        _ip(self.namespace, "link", "set", "lo", "multicast", "on")
        _ip(self.namespace, "route", "replace", MULTICAST_ROUTE, "dev", "lo")

    def bus_down(self) -> None:
        """Take lo down: the bus (and the namespace's loopback) is gone until :meth:`bus_up`."""
        _ip(self.namespace, "link", "set", "lo", "down")


@contextlib.contextmanager
def multicast_host(log_dir: Path, host: str = "can") -> Iterator[MulticastHost]:
    """A fresh namespace ready for udp_multicast; it and every process started in it are
    gone afterwards (checked)."""
    with NetnsHosts(log_dir) as hosts:
        made = MulticastHost(hosts, host)
        yield made
    if made.namespace in existing_test_namespaces():
        raise RuntimeError(f"the namespace {made.namespace} was left behind")
