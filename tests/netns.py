"""A network namespace where python-can's udp_multicast may run (NOTES: "Kernel and network").

Builds on :class:`tests.netns_hosts.NetnsHosts` (which creates namespaces, runs processes
inside them and on exit kills what it started, by PID, and deletes the namespaces) and
adds what CAN over multicast needs: ``lo`` with multicast on and the route
``239.0.0.0/8 dev lo``, so the bus's traffic stays on that namespace's loopback and never
reaches the host's network. Needs root; :func:`skip_unless_netns` skips with the reason.
"""

from __future__ import annotations

import contextlib
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.netns_hosts import NetnsHosts, existing_test_namespaces, netns_unavailable

__all__ = ["MulticastHost", "groups_here", "joined_groups", "multicast_host", "skip_unless_netns"]

MULTICAST_ROUTE = "239.0.0.0/8"


def skip_unless_netns() -> None:
    reason = netns_unavailable()
    if reason is not None:
        pytest.skip(reason)


def _ip(namespace: str, *args: str) -> None:
    result = subprocess.run(["ip", "-n", namespace, *args], capture_output=True, text=True, timeout=20, check=False)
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

    def wait_for_tcp(self, port: int, *, timeout_s: float = 15.0) -> None:
        """Return once something listens on 127.0.0.1:``port`` inside the namespace."""
        probe = ("import socket, sys, time\n"
                 f"end = time.monotonic() + {timeout_s}\n"
                 "while time.monotonic() < end:\n"
                 "    try:\n"
                 f"        socket.create_connection(('127.0.0.1', {port}), 0.2).close(); sys.exit(0)\n"
                 "    except OSError:\n"
                 "        time.sleep(0.05)\n"
                 "sys.exit(1)\n")
        done = subprocess.run(["ip", "netns", "exec", self.namespace, sys.executable, "-c", probe],
                              capture_output=True, text=True, timeout=timeout_s + 10, check=False)
        if done.returncode != 0:
            raise TimeoutError(f"nothing listens on 127.0.0.1:{port} in {self.namespace} after {timeout_s} s")

    def multicast_groups(self) -> set[str]:
        """The IPv4 multicast groups joined on lo inside the namespace (from /proc/net/igmp)."""
        done = subprocess.run(["ip", "netns", "exec", self.namespace, "cat", "/proc/net/igmp"],
                              capture_output=True, text=True, timeout=20, check=True)
        return joined_groups(done.stdout)

    def bus_down(self) -> None:
        """Take the bus away until :meth:`bus_up`: no route to the group any more (sends fail
        with ENETUNREACH, a new bus cannot join the group), while TCP on lo stays up."""
        _ip(self.namespace, "route", "del", MULTICAST_ROUTE, "dev", "lo")


def joined_groups(igmp: str, device: str = "lo") -> set[str]:
    """The groups of ``device`` in a /proc/net/igmp listing, as dotted addresses."""
    groups: set[str] = set()
    current = None
    for line in igmp.splitlines()[1:]:
        if not line.startswith((" ", "\t")):
            fields = line.split()
            current = fields[1].rstrip(":") if len(fields) > 1 else None
        elif current == device:
            group = line.split()[0]
            groups.add(socket.inet_ntoa(int(group, 16).to_bytes(4, "little")))
    return groups


def groups_here(device: str | None = None) -> set[str]:
    """The IPv4 multicast groups joined in this process's namespace (any device if None)."""
    text = Path("/proc/net/igmp").read_text()
    if device is not None:
        return joined_groups(text, device)
    devices = {line.split()[1].rstrip(":") for line in text.splitlines()[1:]
               if line and not line.startswith((" ", "\t")) and len(line.split()) > 1}
    return set().union(*(joined_groups(text, d) for d in devices)) if devices else set()


@contextlib.contextmanager
def multicast_host(log_dir: Path, host: str = "can") -> Iterator[MulticastHost]:
    """A fresh namespace ready for udp_multicast; it and every process started in it are
    gone afterwards (checked)."""
    with NetnsHosts(log_dir) as hosts:
        made = MulticastHost(hosts, host)
        yield made
    if made.namespace in existing_test_namespaces():
        raise RuntimeError(f"the namespace {made.namespace} was left behind")


# -- a probe run inside a namespace: python -m tests.netns faults -------------------------


def _faults_probe() -> int:
    """Put faulty frames and a datagram that is no frame on the udp_multicast bus, then one
    good command; print what the emulator's end counted (JSON)."""
    import json
    import time

    import can

    from afcbench.link.can import CanBusConfig, CanPlantLink
    from afcbench.link.can_codec import CanCodec
    from afcbench.messages import PlantCommand

    config = CanBusConfig.of("udp_multicast")
    delivered: list[object] = []
    with CanPlantLink(config) as plant:
        plant.set_listener(delivered.append)
        foreign = can.Bus(interface="udp_multicast", channel=config.channel)
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            good = CanCodec().encode_command(PlantCommand(t=0.25, u=-0.5, seq=2))
            faults = [
                can.Message(arbitration_id=0x7FF, data=bytes(8), is_extended_id=False),
                can.Message(arbitration_id=0x110, data=good[0][1], is_extended_id=True),
                can.Message(arbitration_id=0x110, data=b"\x01\x02\x03", is_extended_id=False),
                can.Message(arbitration_id=0x110, is_error_frame=True),
                can.Message(arbitration_id=0x110, is_remote_frame=True, dlc=8, is_extended_id=False),
            ]
            for message in faults:
                foreign.send(message)
            raw.sendto(b"not a python-can frame", (config.channel, 43113))
            for state_id in CanCodec().state.ids:  # as the emulator's own frames come back
                foreign.send(can.Message(arbitration_id=state_id, data=bytes(8), is_extended_id=False))
            for frame_id, data in good:
                foreign.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
            deadline = time.monotonic() + 10.0
            while not delivered and time.monotonic() < deadline:
                time.sleep(0.01)
            time.sleep(0.2)
            print(json.dumps({"rejected": dict(plant.rejected), "echoes": plant.can_counters().echoes,
                              "delivered": [repr(m) for m in delivered]}))
        finally:
            raw.close()
            foreign.shutdown()
    return 0


if __name__ == "__main__":
    if sys.argv[1:] != ["faults"]:
        raise SystemExit("usage: python -m tests.netns faults  (inside a namespace made by multicast_host)")
    raise SystemExit(_faults_probe())
