"""A bench across hosts made of network namespaces joined by veth pairs (needs root).

Every address is the test's own, on veths inside its own namespaces (10.213.x.y/30); each
process talks to the routers of those namespaces or to its namespace's own loopback. The
lab files and zenoh configurations started here are the ones shipped in ``deploy/``.
"""

from __future__ import annotations

import json
import os
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.netns_hosts import (
    ROOT,
    NetnsHosts,
    existing_test_namespaces,
    netns_unavailable,
    read_samples,
    wait_for_sample,
)

_UNAVAILABLE = netns_unavailable()
needs_netns = pytest.mark.skipif(_UNAVAILABLE is not None, reason=_UNAVAILABLE or "")

DEPLOY = ROOT / "deploy"


@pytest.fixture()
def workdir(tmp_path: Path) -> Path:
    """The directory the hosts run in: ``deploy/`` as shipped, plus what a test makes."""
    (tmp_path / "deploy").symlink_to(DEPLOY)
    return tmp_path


@pytest.fixture()
def hosts(tmp_path: Path) -> Iterator[NetnsHosts]:
    logs = tmp_path / "logs"
    logs.mkdir()
    with NetnsHosts(logs) as made:
        yield made
        mine = set(made.namespaces.values())
    left = mine & set(existing_test_namespaces())
    assert not left, f"namespaces of this test were left behind: {sorted(left)}"


def _stats(sample: dict, role: str = "emulator") -> dict | None:
    payload = sample["payload"]
    if sample["key"].endswith("/bench/stats") and payload and payload.get("role") == role:
        return payload
    return None


def _status(hosts: NetnsHosts, host: str, *args: str, cwd: Path) -> tuple[int, str]:
    status = hosts.afcbench(host, "status", "status", *args, cwd=cwd)
    code = status.wait(30)
    return code, status.output()


@needs_netns
def test_lab_bench_runs_with_roles_on_three_hosts(hosts: NetnsHosts, workdir: Path) -> None:
    for host in ("hub", "rig", "rtbox"):
        hosts.add_host(host)
    hosts.link("hub", "rig", address_a="10.213.1.1/30", address_b="10.213.1.2/30")
    hosts.link("hub", "rtbox", address_a="10.213.2.1/30", address_b="10.213.2.2/30")
    lab = "deploy/lab/bench.toml"
    ups = {host: hosts.afcbench(host, "up", "-q", "up", "--config", lab, "--host-name", host, cwd=workdir)
           for host in ("hub", "rig", "rtbox")}
    seen = workdir / "hub-seen.jsonl"
    hosts.probe("hub", "listen", "listen", "--zenoh-config", "deploy/lab/client.json5",
                "--key", "afc/lab1/controller/telemetry", "--key", "afc/lab1/bench/stats",
                "--out", str(seen), "--duration", "60", cwd=workdir)
    try:
        # The controller (rtbox) answers the emulator (rig) through the hub's router.
        wait_for_sample(seen, lambda s: s["key"].endswith("/telemetry") and s["payload"]["t"] > 1.0,
                        timeout=45, what="of controller telemetry past t = 1 s")
        running = wait_for_sample(seen, lambda s: (p := _stats(s)) is not None and p["samples"] > 400
                                  and not p["fault"], timeout=15, what="of a running emulator")
        assert running["payload"]["rate_hz"] > 300
        code, out = _status(hosts, "hub", "--zenoh-config", "deploy/lab/client.json5", "--json", cwd=workdir)
        assert code == 0, out
        benches = json.loads(out[out.index("{"):])["benches"]
        assert set(benches["lab1"]) >= {"emulator", "controller", "dashboard", "recorder"}, out
    finally:
        codes = {host: up.stop(20) for host, up in ups.items()}
    assert codes == {"hub": 0, "rig": 0, "rtbox": 0}, {h: u.output()[-2000:] for h, u in ups.items()}
    assert (workdir / "lab1.mcap").stat().st_size > 0, "the hub's recorder wrote the bench"


def _make_certs(out: Path, *router_hosts: str) -> None:
    words = [w for h in router_hosts for w in ("--router-host", h)]
    subprocess.run(["bash", str(DEPLOY / "secure" / "make-certs.sh"), *words, str(out)], check=True,
                   capture_output=True)


@needs_netns
def test_secure_bench_across_two_routers_refuses_and_recovers(hosts: NetnsHosts, workdir: Path) -> None:
    hosts.add_host("rig")
    hosts.add_host("rtbox")
    hosts.link("rig", "rtbox", address_a="10.213.3.1/30", address_b="10.213.3.2/30")
    _make_certs(workdir / "certs", "10.213.3.1")
    # A client that trusts the lab CA but shows a certificate of another CA (same CN).
    rogue = workdir / "rogue"
    _make_certs(rogue / "made")
    (rogue / "certs").mkdir()
    (rogue / "certs" / "ca.pem").write_bytes((workdir / "certs" / "ca.pem").read_bytes())
    for suffix in ("pem", "key"):
        (rogue / "certs" / f"observer.{suffix}").write_bytes((rogue / "made" / f"observer.{suffix}").read_bytes())

    lab = "deploy/secure/bench.toml"
    ups = {host: hosts.afcbench(host, "up", "-q", "up", "--config", lab, "--host-name", host, cwd=workdir)
           for host in ("rig", "rtbox")}
    seen = workdir / "rig-seen.jsonl"
    hosts.probe("rig", "listen", "listen", "--zenoh-config", "deploy/secure/mtls/observer.json5",
                "--key", "afc/sec1/plant/state", "--key", "afc/sec1/plant/command", "--key", "afc/sec1/bench/stats",
                "--out", str(seen), "--duration", "90", cwd=workdir)
    try:
        running = wait_for_sample(seen, lambda s: (p := _stats(s)) is not None and p["samples"] > 400
                                  and not p["fault"], timeout=45, what="of the emulator answered over TLS")
        assert running["payload"]["rate_hz"] > 300
        code, out = _status(hosts, "rig", "--zenoh-config", "deploy/secure/mtls/observer.json5", "--json", cwd=workdir)
        assert code == 0, out
        assert set(json.loads(out[out.index("{"):])["benches"]["sec1"]) >= {"emulator", "controller"}, out

        # A certificate of another CA gets no session (no certificate at all, or plain TCP,
        # neither: tests/test_deploy_configs.py).
        code, out = _status(hosts, "rtbox", "--zenoh-config", str(DEPLOY / "secure" / "mtls" / "observer.json5"),
                            cwd=rogue)
        assert code == 2 and "cannot connect to tls/127.0.0.1:7447" in out, out

        # The dashboard's identity: its friction put is applied, its plant/command put refused.
        bogus = json.dumps({"t": 0.0, "u": 0.4242, "seq": 987654321})
        put = hosts.probe("rtbox", "put", "put", "--zenoh-config", "deploy/secure/mtls/dashboard.json5",
                          "--key", "afc/sec1/plant/command", "--payload", bogus,
                          "--key", "afc/sec1/plant/friction", "--payload", json.dumps({"friction_level": 3.75}),
                          "--count", "10", "--interval", "0.05", "--settle", "0.3", cwd=workdir)
        assert put.wait(30) == 0, put.output()
        wait_for_sample(seen, lambda s: s["key"].endswith("/plant/state") and s["payload"]["friction_level"] == 3.75,
                        timeout=10, what="with the dashboard's friction level applied")
        commands = [s["payload"] for s in read_samples(seen) if s["key"].endswith("/plant/command")]
        assert len(commands) > 400, "the controller's commands do cross to the rig"
        assert not [c for c in commands if c["seq"] == 987654321], "the dashboard's plant/command got through"

        # Cut the link: the emulator's watchdog trips; back up: the bench recovers. (Only what
        # the emulator reports after each step counts: a loaded machine may trip it earlier.)
        before = [p for s in read_samples(seen) if (p := _stats(s)) is not None][-1]
        cut_at = len(read_samples(seen))
        hosts.set_link("rig", "rtbox", up=False)
        tripped = wait_for_sample(seen, lambda s: (p := _stats(s)) is not None and p["fault"]
                                  and p["watchdog_faults"] > before["watchdog_faults"], after=cut_at,
                                  timeout=10, what="of the emulator's watchdog fault")["payload"]
        back_at = len(read_samples(seen))
        hosts.set_link("rig", "rtbox", up=True)
        wait_for_sample(seen, lambda s: (p := _stats(s)) is not None and not p["fault"]
                        and p["samples"] > tripped["samples"] + 400, after=back_at, timeout=30,
                        what="of the bench recovered")
        answered = [s for s in read_samples(seen)[back_at:] if s["key"].endswith("/plant/command")]
        assert answered, "commands cross the link again"
        assert all(up.process.poll() is None for up in ups.values()), "no process died on the cut"
    finally:
        codes = {host: up.stop(20) for host, up in ups.items()}
    assert codes == {"rig": 0, "rtbox": 0}, {h: u.output()[-2000:] for h, u in ups.items()}


def test_without_root_the_skip_says_why(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    assert netns_unavailable() == "network namespaces need root (ip netns add); CI runs these tests as root"


def test_addresses_stay_inside_the_test_network(tmp_path: Path) -> None:
    hosts = NetnsHosts(tmp_path)
    with pytest.raises(ValueError, match="outside the test network"):
        hosts.link("a", "b", address_a="192.168.1.1/30", address_b="10.213.0.2/30")
