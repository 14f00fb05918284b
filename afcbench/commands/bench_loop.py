"""``afcbench bench loop``: the live bench's timing, with real processes over a real link.

With ``--transport can --can-interface udp_multicast`` the benchmark never runs in the
host's network namespace: it creates a temporary namespace (``ip netns add``, ``lo`` up
with multicast on and the route ``239.0.0.0/8 dev lo``; needs root), runs itself inside
it, and deletes it afterwards — unless it already runs inside a named namespace.
``--baseline`` measures the Zenoh link the same way right after, in the same namespace,
and reports both beside the load average. ``--floor`` then measures what the host and
transport give a loop that does no work (``afcbench bench host``) and says whether the
issue's target is within reach above that floor.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from afcbench.errors import TransportError
from afcbench.link.factory import Transport, add_link_arguments, link_arguments
from afcbench.node import cpu_latency_argument
from afcbench.rt import fifo_argument, loop_fifo_priority

__all__ = ["add_parser", "bench_loop"]

_LIMITS: dict[Transport, dict[str, Any]] = {
    Transport.ZENOH: {"p99_us": 500.0, "misses": {400.0: 0.0, 1000.0: 0.001}, "lockstep": 3_000},
    Transport.CAN: {"p99_us": 250.0, "misses": {1000.0: 0.001}, "lockstep": 10_000},
}
"""the issues' targets as numbers: latency p99, the miss ratio allowed at a rate, lockstep steps/s"""
_TARGETS = {
    Transport.ZENOH: {"400 Hz": "no miss in 60 s, p99 <= 500 us", "1 kHz": "misses <= 0.1 %, p99 <= 500 us",
                      "lockstep": ">= 3000 steps/s"},
    Transport.CAN: {"1 kHz": "misses <= 0.1 %, p99 <= 250 us", "lockstep": ">= 10000 steps/s"},
}
_NAMESPACE_SETUP = (("link", "set", "lo", "up"), ("link", "set", "lo", "multicast", "on"),
                    ("route", "add", "239.0.0.0/8", "dev", "lo"))


def bench_loop(args: argparse.Namespace) -> dict[str, Any]:
    """The real bench (router, controller, emulator as processes) for a while; its figures."""
    from afcbench.launcher import choose_loop_endpoint, free_tcp_endpoint
    from afcbench.link.can import network_namespace_name

    if needs_own_namespace(args):
        return in_own_namespace(["bench", "loop", *_argv(args)], timeout_s=3 * args.duration + 180
                                + (3 * args.floor_duration + 120 if args.floor else 0))
    choose_loop_endpoint(args, via_router=args.via_router)  # as `afcbench up` does
    result = _measure(args, link_words=link_arguments(args))
    if args.baseline:
        if Transport(args.transport) is Transport.ZENOH:  # the same bench with the loop through the router: two hops per message
            result["via_router_baseline"] = _measure(args, link_words=["--transport", Transport.ZENOH.value])
        else:
            result["zenoh_baseline"] = _measure(args, link_words=["--transport", Transport.ZENOH.value,
                                                                  "--loop-endpoint", free_tcp_endpoint()])
    if args.floor:
        _add_floor(result, args)
    result["network_namespace"] = network_namespace_name()
    result["cpus"] = os.cpu_count()
    result["load_average"] = [round(x, 2) for x in os.getloadavg()]
    return result


def _argv(args: argparse.Namespace) -> list[str]:
    return ["--rate", repr(args.rate), "--duration", repr(args.duration), "--clock", args.clock,
            "--scenario", args.scenario, *link_arguments(args), *(["--baseline"] if args.baseline else []),
            *(["--floor", "--floor-duration", repr(args.floor_duration)] if args.floor else []),
            *(["--via-router"] if args.via_router else []),
            "--fifo", str(args.fifo), "--telemetry-every", str(args.telemetry_every),
            *(["--cpu-dma-latency", str(args.cpu_dma_latency)] if args.cpu_dma_latency is not None else [])]


def _add_floor(result: dict[str, Any], args: argparse.Namespace) -> None:
    """``bench host`` at the loop's rate, link and scheduling, and whether the issue's
    target is within reach above it (:func:`afcbench.host_floor.floor_verdict`)."""
    from afcbench.commands.bench_host import floor_of
    from afcbench.host_floor import floor_verdict

    transport = Transport(args.transport)
    floor = result["floor"] = floor_of(args, duration_s=args.floor_duration)
    limits = _LIMITS[transport]
    miss_limit = None if args.clock == "lockstep" else limits["misses"].get(args.rate)
    reachable, reasons = floor_verdict(clock=args.clock, rate_hz=args.rate, p99_limit_us=limits["p99_us"],
                                       miss_limit=miss_limit, lockstep_target=limits["lockstep"], floor=floor)
    result["target_reachable_here"] = reachable
    result["out_of_reach_because"] = reasons


def needs_own_namespace(args: argparse.Namespace) -> bool:
    """True for udp_multicast outside a named network namespace: the benchmark then runs
    itself inside a temporary one (:func:`in_own_namespace`)."""
    from afcbench.link.can import network_namespace_name

    multicast = Transport(args.transport) is Transport.CAN and args.can_interface == "udp_multicast"
    return multicast and network_namespace_name() is None


def _ip(*words: str) -> None:
    done = subprocess.run(["ip", *words], capture_output=True, text=True, timeout=30, check=False)
    if done.returncode != 0:
        raise TransportError(f"ip {' '.join(words)}: {done.stderr.strip() or f'exit code {done.returncode}'}")


@contextlib.contextmanager
def _multicast_namespace() -> Iterator[str]:
    """A temporary network namespace with multicast on its loopback only; deleted on exit."""
    if os.geteuid() != 0:
        raise TransportError("a benchmark with --can-interface udp_multicast runs in a network namespace of "
                             "its own and creating one needs root (ip netns add); it never runs udp_multicast "
                             "in the default namespace")
    name = f"afcbench-loop-{os.getpid()}"
    _ip("netns", "add", name)
    try:
        for words in _NAMESPACE_SETUP:
            _ip("-n", name, *words)
        yield name
    finally:
        _ip("netns", "delete", name)


def in_own_namespace(argv: list[str], *, timeout_s: float) -> dict[str, Any]:
    """``afcbench ARGV`` (a benchmark printing JSON) inside a temporary multicast namespace."""
    with _multicast_namespace() as name:
        done = subprocess.run(["ip", "netns", "exec", name, sys.executable, "-m", "afcbench.cli", *argv],
                              capture_output=True, text=True, timeout=timeout_s, check=False)
    if done.returncode != 0:
        raise TransportError(f"the benchmark inside namespace {name} failed: {done.stderr.strip()[-2000:]}")
    result: dict[str, Any] = json.loads(done.stdout)
    result["network_namespace"] = f"{name} (temporary, deleted)"
    return result


def _measure(args: argparse.Namespace, *, link_words: list[str]) -> dict[str, Any]:
    from afcbench.launcher import cli_command, free_tcp_endpoint, loop_process_words, wait_for_tcp

    endpoint = free_tcp_endpoint()
    Ts = 1.0 / args.rate
    lockstep = args.clock == "lockstep"
    # Lockstep runs as fast as it can: a long scenario, stopped after --duration wall seconds.
    overrides = ["--set", f"controller.Ts={Ts!r}", "--set", f"duration={1e6 if lockstep else args.duration + 5}"]
    scenario = [args.scenario, *overrides]
    fifo = loop_fifo_priority(args.fifo, clock=args.clock)
    common = ["--bench", "benchloop", "--connect", endpoint, *link_words, *loop_process_words(args)]  # as `up`

    def cli(*words: str) -> list[str]:
        return cli_command(*words, quiet=True)

    cpu_before = _children_cpu_s()
    with tempfile.TemporaryDirectory() as tmp:
        emulator_json = Path(tmp) / "emulator.json"
        controller_json = Path(tmp) / "controller.json"
        processes = [subprocess.Popen(cli("router", "--listen", endpoint))]
        try:
            wait_for_tcp(endpoint, timeout_s=10.0)
            processes.append(subprocess.Popen(cli("controller", *scenario, *common, "--stats-json", str(controller_json),
                                                  "--telemetry-every", str(args.telemetry_every))))
            time.sleep(0.5)
            emulator = subprocess.Popen(cli("emulator", *scenario, *common, "--clock", args.clock,
                                            "--duration", str(args.duration), "--stats-json", str(emulator_json)))
            processes.append(emulator)
            emulator.wait(args.duration + 60)
        finally:
            for process in reversed(processes):
                if process.poll() is None:
                    process.terminate()
                    process.wait(10)
        if not emulator_json.exists():
            raise TransportError(f"the emulator wrote no figures (exit code {emulator.returncode})")
        emulator_totals = json.loads(emulator_json.read_text())
        controller_totals = json.loads(controller_json.read_text()) if controller_json.exists() else {}
    cpu_s = _children_cpu_s() - cpu_before
    transport = Transport(link_words[1])
    return {
        "benchmark": "loop",
        "transport": transport.value,
        "link": " ".join(link_words),
        "sched_fifo": fifo,
        "cpu_dma_latency_us": args.cpu_dma_latency,
        "telemetry_every": args.telemetry_every,
        "loop_path": ("can bus" if transport is Transport.CAN else
                      "direct peer-to-peer" if "--loop-endpoint" in link_words else "via the router"),
        "clock": args.clock,
        "rate_hz_requested": None if lockstep else args.rate,
        "duration_s": args.duration,
        "samples": emulator_totals["samples"],
        "achieved_rate_hz": round(emulator_totals["rate_hz"], 2),
        "latency_p50_us": emulator_totals["latency_p50_us"],
        "latency_p99_us": emulator_totals["latency_p99_us"],
        "latency_p999_us": emulator_totals["latency_p999_us"],
        "latency_max_us": emulator_totals["latency_max_us"],
        "deadline_misses": emulator_totals["deadline_misses"],
        "deadline_miss_ratio": emulator_totals["miss_ratio"],
        "startup_samples": emulator_totals.get("startup_samples", 0),
        "watchdog_faults": emulator_totals["watchdog_faults"],
        "rejected": emulator_totals["rejected"],
        "controller_compute_p50_us": controller_totals.get("latency_p50_us"),
        "controller_compute_p99_us": controller_totals.get("latency_p99_us"),
        "cpu_us_per_sample_all_processes": round(1e6 * cpu_s / max(emulator_totals["samples"], 1), 1),
        "cpu_us_per_sample_loop": round(1e6 * (emulator_totals.get("cpu_s", 0.0) + controller_totals.get("cpu_s", 0.0))
                                        / max(emulator_totals["samples"], 1), 1),
        "targets": _TARGETS[transport],
        "target_met": _target_met(transport, args, emulator_totals),
    }


def _target_met(transport: Transport, args: argparse.Namespace, totals: dict[str, Any]) -> bool | None:
    """Whether this run meets the issue's target for its transport, clock and rate (None:
    no target names this rate). The 400 Hz target is stated for 60 s; a shorter run that
    meets it is reported as met for its own length."""
    limits = _LIMITS[transport]
    if args.clock == "lockstep":
        return bool(totals["rate_hz"] >= limits["lockstep"])
    miss_limit = limits["misses"].get(args.rate)
    if miss_limit is None:
        return None
    p99 = totals["latency_p99_us"]
    if p99 is None:
        return False
    misses_ok = totals["deadline_misses"] == 0 if miss_limit == 0 else totals["miss_ratio"] <= miss_limit
    return bool(misses_ok and p99 <= limits["p99_us"])


def _children_cpu_s() -> float:
    """CPU seconds (user + system) of this process's finished children: router, controller
    and emulator together, once they are reaped."""
    import resource

    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def add_parser(benches: Any, *, run: Callable[[argparse.Namespace], int]) -> None:
    loop = benches.add_parser("loop", help="the live bench's sensor-to-actuator latency and deadline misses")
    loop.add_argument("--rate", type=float, default=400.0, metavar="HZ", help="sample rate (default 400, the paper's)")
    loop.add_argument("--duration", type=float, default=10.0, metavar="S", help="wall seconds measured (default 10)")
    loop.add_argument("--clock", choices=["wall", "lockstep"], default="wall")
    add_link_arguments(loop)
    loop.add_argument("--via-router", action="store_true",
                      help="with --transport zenoh: route the loop through the router (default: a direct link)")
    loop.add_argument("--baseline", action="store_true",
                      help="also measure a baseline the same way, right after: the loop through the router "
                           "(zenoh), or the direct Zenoh loop (can)")
    loop.add_argument("--floor", action="store_true",
                      help="then measure the host's floor (`bench host`: the timer alone, bare round trips over "
                           "the same transport) and say whether the target is within reach above it")
    loop.add_argument("--floor-duration", type=float, default=10.0, metavar="S",
                      help="seconds for each part of --floor (default 10)")
    loop.add_argument("--telemetry-every", type=int, default=1, metavar="N",
                      help="controller telemetry for one sample in N, as `afcbench up --telemetry-every` (default 1)")
    loop.add_argument("--fifo", type=fifo_argument, default="auto", metavar="auto|off|PRIORITY",
                      help="SCHED_FIFO for emulator and controller, as `afcbench up --fifo` (default auto)")
    loop.add_argument("--cpu-dma-latency", type=cpu_latency_argument, default=None, metavar="US",
                      help="emulator and controller hold the CPUs' wake-up latency at US us, as `afcbench up "
                           "--cpu-dma-latency` (default: not asked)")
    loop.add_argument("--scenario", default="servo-bench", help="scenario run by the bench (default servo-bench)")
    loop.set_defaults(func=run, bench_func=bench_loop)
