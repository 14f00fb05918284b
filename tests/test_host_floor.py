"""The floor under the loop's figures (`afcbench bench host`, `bench loop --floor`): the
emulator's timer alone and bare round trips over real transports, between real processes
(a real Zenoh direct link on loopback; python-can's udp_multicast only inside a namespace
the benchmark creates). Timing figures are checked for consistency, never for speed."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from afcbench.host_floor import RoundTripEnd, floor_verdict, free_round_trips, paced_round_trips, timer_floor
from afcbench.launcher import free_tcp_endpoint
from tests.conftest import ROOT
from tests.netns import groups_here, skip_unless_netns

GROUP = "239.74.163.2"


def _ordered(figures: dict, prefix: str) -> None:
    p50, p99, p999, top = (figures[f"{prefix}_{q}_us"] for q in ("p50", "p99", "p999", "max"))
    assert 0 <= p50 <= p99 <= p999 <= top


def test_timer_floor_wakes_once_per_period_and_reports_its_lateness() -> None:
    floor = timer_floor(rate_hz=200.0, duration_s=0.5)
    assert floor["wakeups"] == 100
    _ordered(floor, "late")
    assert 0 <= floor["late_over_period"] <= floor["wakeups"]
    assert floor["late_over_period_ratio"] == round(floor["late_over_period"] / 100, 6)
    assert floor["steal_ms"] is None or floor["steal_ms"] >= 0


def test_zenoh_round_trips_are_answered_by_a_separate_process() -> None:
    end = RoundTripEnd(transport="zenoh", endpoint=free_tcp_endpoint())
    paced = paced_round_trips(end, rate_hz=200.0, duration_s=1.0, fifo=None)
    assert paced["sent"] == 200 and paced["path"] == "direct peer-to-peer"
    # Drop congestion control may lose a message on a loaded runner; nearly all come back.
    assert paced["answered"] >= 180
    _ordered(paced, "latency")
    assert paced["latency_p50_us"] > 0
    assert paced["over_period"] >= paced["sent"] - paced["answered"]
    free = free_round_trips(end, duration_s=1.0)
    assert free["round_trips"] > 50
    assert free["round_trips_per_s"] == pytest.approx(free["round_trips"], rel=0.2)


def test_verdict_names_each_floor_that_puts_the_target_out_of_reach() -> None:
    floor = {
        "timer": {"late_over_period": 3, "late_over_period_ratio": 0.000125},
        "paced_round_trips": {"path": "direct peer-to-peer", "latency_p99_us": 800.0, "over_period": 0,
                              "over_period_ratio": 0.0},
        "free_round_trips": {"path": "direct peer-to-peer", "round_trips_per_s": 2500.0},
    }
    common = {"rate_hz": 400.0, "p99_limit_us": 500.0, "lockstep_target": 3000.0, "floor": floor}
    reachable, reasons = floor_verdict(clock="wall", miss_limit=0.0, **common)
    assert not reachable and len(reasons) == 2
    assert "p99 800 us" in reasons[0] and "timer alone woke more than one period late 3 times" in reasons[1]
    # With 0.1 % of misses allowed only the round trip's p99 is out of reach.
    assert floor_verdict(clock="wall", miss_limit=0.001, **common)[1] == reasons[:1]
    assert "2,500/s, below the 3,000 steps/s" in floor_verdict(clock="lockstep", miss_limit=None, **common)[1][0]
    floor["paced_round_trips"]["latency_p99_us"] = 400.0
    floor["timer"].update(late_over_period=0, late_over_period_ratio=0.0)
    floor["free_round_trips"]["round_trips_per_s"] = 4000.0
    assert floor_verdict(clock="wall", miss_limit=0.0, **common) == (True, [])
    assert floor_verdict(clock="lockstep", miss_limit=None, **common) == (True, [])


def test_bench_loop_floor_says_whether_its_target_is_within_reach() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "afcbench.cli", "bench", "loop", "--clock", "lockstep", "--duration", "2",
         "--floor", "--floor-duration", "1"],
        capture_output=True, text=True, timeout=240, cwd=ROOT, check=False,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout)
    floor = result["floor"]
    assert floor["benchmark"] == "host" and floor["paced_round_trips"]["transport"] == "zenoh"
    ceiling = floor["free_round_trips"]["round_trips_per_s"]
    assert result["target_reachable_here"] == (ceiling >= 3000)
    assert bool(result["out_of_reach_because"]) == (not result["target_reachable_here"])


def test_bench_host_over_udp_multicast_runs_in_a_namespace_of_its_own() -> None:
    skip_unless_netns()
    done = subprocess.run(
        [sys.executable, "-m", "afcbench.cli", "bench", "host", "--transport", "can", "--can-interface",
         "udp_multicast", "--rate", "500", "--duration", "1"],
        capture_output=True, text=True, timeout=180, cwd=ROOT, check=False,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout)
    paced, free = result["paced_round_trips"], result["free_round_trips"]
    assert paced["path"] == free["path"] == "can bus"
    assert paced["sent"] == 500 and paced["answered"] >= 450
    _ordered(paced, "latency")
    assert free["round_trips"] > 50
    name = result["network_namespace"].split()[0]
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, check=True).stdout
    assert name.startswith("afcbench-loop-") and name not in listed
    assert GROUP not in groups_here()
