"""The bench over python-can's udp_multicast between real processes, inside a network
namespace that each test creates (lo up, multicast on, 239.0.0.0/8 on lo) and deletes.

Everything runs inside: the zenoh router (tcp/127.0.0.1:PORT of the namespace), the bench,
and the probe that writes what the test reads. Multicast never reaches the default
namespace: the tests check that the group is joined inside and nowhere outside. Needs
root (skipped with the reason otherwise; CI runs them as root).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from afcbench.link.can import DEFAULT_CHANNELS, CanInterface
from afcbench.scenario import load_scenario
from afcbench.simulate import simulate_run
from tests.bench_helpers import TelemetrySink, free_port
from tests.conftest import ROOT
from tests.netns import MulticastHost, groups_here, multicast_host, skip_unless_netns
from tests.netns_hosts import read_samples, wait_for_sample

GROUP = DEFAULT_CHANNELS[CanInterface.UDP_MULTICAST]
CAN = ["--transport", "can", "--can-interface", "udp_multicast"]


@pytest.fixture
def host(tmp_path: Path) -> Iterator[MulticastHost]:
    skip_unless_netns()
    with multicast_host(tmp_path) as made:
        yield made


def _router(host: MulticastHost) -> str:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    host.hosts.afcbench(host.host, "router", "-q", "router", "--listen", endpoint)
    host.wait_for_tcp(port)
    return endpoint


def _listen(host: MulticastHost, endpoint: str, bench: str, out: Path, *keys: str) -> None:
    words = [w for key in keys for w in ("--key", f"afc/{bench}/{key}")]
    host.hosts.probe(host.host, "listen", "listen", "--connect", endpoint, *words, "--out", str(out),
                     "--duration", "60")
    time.sleep(1.0)  # the probe's subscriptions reach the router


def _payloads(path: Path, suffix: str) -> list[dict]:
    return [s["payload"] for s in read_samples(path) if s["key"].endswith(suffix)]


def test_up_over_udp_multicast_tracks_like_offline_and_stays_in_its_namespace(
    host: MulticastHost, tmp_path: Path
) -> None:
    endpoint = _router(host)
    out = tmp_path / "bench.jsonl"
    _listen(host, endpoint, "canup", out, "controller/telemetry", "bench/stats")
    assert GROUP not in groups_here(), "some process of the default namespace joined the bench's group"
    up = host.hosts.afcbench(host.host, "up", "up", "servo-bench", "--set", "duration=8.2", "--headless",
                             *CAN, "--bench", "canup", "--connect", endpoint)
    wait_for_sample(out, lambda s: s["key"].endswith("telemetry"), timeout=30, what="telemetry")
    assert GROUP in host.multicast_groups(), "the CAN bus is the namespace's loopback"
    assert GROUP not in groups_here(), "the multicast group must never be joined outside the namespace"
    assert up.wait(90) == 0, up.output()
    telemetry = _payloads(out, "telemetry")
    stats = _payloads(out, "stats")
    offline = TelemetrySink()
    simulate_run(load_scenario("servo-bench", overrides=["duration=8.2"]), sink=offline)
    # the same checks as tests/test_bench_live.py makes over Zenoh
    live_end = [m for m in telemetry if 3.8 <= m["t"] <= 3.99]
    offline_end = [m for m in offline.telemetry if 3.8 <= m.t <= 3.99]
    assert live_end and max(abs(m["error"]) for m in live_end) <= 0.0101
    assert max(abs(m.error) for m in offline_end) <= 0.0101
    ramp_end = [m for m in telemetry if 7.9 <= m["t"] <= 7.99]
    assert ramp_end and ramp_end[-1]["kc_hat"] == pytest.approx(2.0, rel=0.05)
    emulator = [s for s in stats if s["role"] == "emulator"]
    controller = [s for s in stats if s["role"] == "controller"]
    assert emulator and emulator[-1]["samples"] >= 0.9 * 8.2 / 0.0025
    assert emulator[-1]["rejected"] == 0 and controller[-1]["rejected"] == 0


def test_a_lost_bus_trips_the_watchdog_is_reported_and_both_ends_carry_on_when_it_is_back(
    host: MulticastHost, tmp_path: Path
) -> None:
    """The bus goes away for 3 s: no route to the group, so sends fail (ENETUNREACH) and a
    new bus cannot join the group, while zenoh's TCP on lo stays up. The emulator's end sees
    its sends fail and retries with backoff; its watchdog trips; the controller, which
    only answers states, reports the silence; both carry on when the bus is back."""
    endpoint = _router(host)
    out = tmp_path / "stats.jsonl"
    _listen(host, endpoint, "canlost", out, "bench/stats")
    common = ["servo-bench", "--bench", "canlost", "--connect", endpoint, *CAN]
    controller = host.hosts.afcbench(host.host, "controller", "controller", *common)
    emulator = host.hosts.afcbench(host.host, "emulator", "emulator", *common, "--duration", "40")

    def emulator_stats(predicate):
        return lambda s: s["payload"]["role"] == "emulator" and predicate(s["payload"])

    wait_for_sample(out, emulator_stats(lambda p: p["samples"] > 200), timeout=30, what="a running bench")
    host.bus_down()
    faulted = wait_for_sample(out, emulator_stats(lambda p: p["fault"]), timeout=10, what="a watchdog fault")
    time.sleep(3.0)
    host.bus_up()
    wait_for_sample(out, emulator_stats(lambda p: not p["fault"] and p["samples"] > faulted["payload"]["samples"] + 400),
                    timeout=20, what="the fault cleared and the loop running again")
    assert emulator.stop() == 0 and controller.stop() == 0
    emulator_log, controller_log = emulator.log.read_text(), controller.log.read_text()
    assert "the CAN bus udp_multicast:239.74.163.2 is lost" in emulator_log, emulator_log[-3000:]
    assert "attempt 1 to reopen the CAN bus failed" in emulator_log and "is back" in emulator_log
    assert "watchdog: no valid command" in emulator_log and "commands are back" in emulator_log
    assert "no plant/state for" in controller_log and "plant/state is back" in controller_log, controller_log[-3000:]
    last = [s["payload"] for s in read_samples(out) if s["payload"]["role"] == "emulator"][-1]
    assert last["watchdog_faults"] >= 1 and not last["fault"]


def test_faults_on_a_real_udp_multicast_bus_are_counted_and_never_decoded(host: MulticastHost) -> None:
    probe = host.hosts.run(host.host, "faults", [sys.executable, "-m", "tests.netns", "faults"], cwd=ROOT)
    assert probe.wait(60) == 0, probe.log.read_text()
    result = json.loads(probe.log.read_text().strip().splitlines()[-1])
    assert result["rejected"] == {"unknown-id": 2, "dlc": 1, "error-frame": 1, "remote-frame": 1, "malformed": 1}
    assert result["echoes"] == 3
    assert result["delivered"] == ["PlantCommand(t=0.25, u=-0.5, seq=2)"]


def test_bench_loop_creates_and_deletes_its_own_namespace(tmp_path: Path) -> None:
    skip_unless_netns()
    done = subprocess.run(
        [sys.executable, "-m", "afcbench.cli", "bench", "loop", *CAN, "--clock", "lockstep", "--duration", "1"],
        capture_output=True, text=True, timeout=120, cwd=ROOT, check=False,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout)
    assert result["transport"] == "can" and result["samples"] > 100 and result["rejected"] == 0
    name = result["network_namespace"].split()[0]
    assert name.startswith("afcbench-loop-")
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, check=True).stdout
    assert name not in listed, "the benchmark deletes its namespace"
    assert GROUP not in groups_here()
