"""``afcbench bench fleet``: several benches (bench ids) sharing one router on this machine.

Each bench is a real controller process and a real emulator process, all on one
``afcbench router``. First one bench alone (the baseline), then ``--benches N`` together,
in the same run and on the same router; each emulator's ``--stats-json`` gives its
sensor-to-actuator latency and deadline misses. Prints JSON. Every phase is bounded in
time and stops its processes itself.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from afcbench.errors import AfcbenchError

__all__ = ["add_parser", "bench_fleet"]

_log = logging.getLogger(__name__)

_START_TIMEOUT_S = 60.0
_STOP_TIMEOUT_S = 10.0
_MAX_BENCHES = 32


class FleetError(AfcbenchError, RuntimeError):
    """A process of the fleet did not start or did not report its figures."""


def _free_endpoint() -> str:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{probe.getsockname()[1]}"


def _cli(*words: str) -> list[str]:
    return [sys.executable, "-m", "afcbench.cli", "-q", *words]


def _stop(processes: list[subprocess.Popen[bytes]]) -> None:
    for process in reversed(processes):
        if process.poll() is None:
            process.terminate()
    for process in reversed(processes):
        try:
            process.wait(_STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def _wait_alive(endpoint: str, benches: list[str], role: str, *, timeout_s: float) -> None:
    from afcbench.link.zenoh import list_alive
    from afcbench.zenoh_config import Mode, make_config, open_session

    deadline = time.monotonic() + timeout_s
    with open_session(make_config(mode=Mode.CLIENT, connect=[endpoint])) as session:
        while True:
            alive = list_alive(session, timeout_s=1.0)
            missing = [b for b in benches if role not in alive.get(b, set())]
            if not missing:
                return
            if time.monotonic() > deadline:
                raise FleetError(f"no {role} alive on {', '.join(missing)} after {timeout_s:.0f} s")
            time.sleep(0.2)


def _phase(endpoint: str, benches: list[str], args: argparse.Namespace, tmp: Path) -> list[dict[str, Any]]:
    """Run ``benches`` together for ``args.duration`` s; the figures of each bench."""
    scenario = [args.scenario, "--set", f"controller.Ts={1.0 / args.rate!r}", "--set", f"duration={args.duration + 60}"]
    controllers: list[subprocess.Popen[bytes]] = []
    emulators: list[subprocess.Popen[bytes]] = []
    try:
        for bench in benches:
            controllers.append(subprocess.Popen(_cli("controller", *scenario, "--bench", bench, "--connect", endpoint,
                                                     "--stats-json", str(tmp / f"{bench}-controller.json"))))
        _wait_alive(endpoint, benches, "controller", timeout_s=_START_TIMEOUT_S)
        for bench in benches:
            emulators.append(subprocess.Popen(_cli("emulator", *scenario, "--bench", bench, "--connect", endpoint,
                                                   "--duration", str(args.duration),
                                                   "--stats-json", str(tmp / f"{bench}-emulator.json"))))
        deadline = time.monotonic() + args.duration + _START_TIMEOUT_S
        for emulator in emulators:
            emulator.wait(max(deadline - time.monotonic(), 0.1))
    except subprocess.TimeoutExpired as err:
        raise FleetError(f"an emulator did not stop within {args.duration + _START_TIMEOUT_S:.0f} s") from err
    finally:
        _stop(emulators + controllers)
    figures = []
    for bench in benches:
        path = tmp / f"{bench}-emulator.json"
        if not path.exists():
            raise FleetError(f"the emulator of {bench} wrote no figures ({path.name})")
        emulator = json.loads(path.read_text())
        controller_path = tmp / f"{bench}-controller.json"
        controller = json.loads(controller_path.read_text()) if controller_path.exists() else {}
        figures.append({
            "bench": bench,
            "samples": emulator["samples"],
            "achieved_rate_hz": round(emulator["rate_hz"], 1),
            "latency_p50_us": _round(emulator["latency_p50_us"]),
            "latency_p99_us": _round(emulator["latency_p99_us"]),
            "latency_max_us": _round(emulator["latency_max_us"]),
            "deadline_misses": emulator["deadline_misses"],
            "miss_ratio": round(emulator["miss_ratio"], 5),
            "watchdog_faults": emulator["watchdog_faults"],
            "controller_compute_p99_us": _round(controller.get("latency_p99_us")),
        })
    return figures


def _round(value: float | None) -> float | None:
    return None if value is None else round(value, 1)


def _summary(figures: list[dict[str, Any]], *, period_us: float) -> dict[str, Any]:
    worst_p99 = max((f["latency_p99_us"] or 0.0) for f in figures)
    worst_miss = max(f["miss_ratio"] for f in figures)
    return {
        "worst_latency_p99_us": worst_p99,
        "total_deadline_misses": sum(f["deadline_misses"] for f in figures),
        "worst_miss_ratio": worst_miss,
        "saturated": worst_p99 > period_us or worst_miss > 0.01,
    }


def bench_fleet(args: argparse.Namespace) -> dict[str, Any]:
    """The baseline (one bench), then ``args.benches`` benches, on one router; their figures."""
    if not 1 <= args.benches <= _MAX_BENCHES:
        raise FleetError(f"--benches must be in 1..{_MAX_BENCHES}, got {args.benches}")
    if not args.rate > 0 or not args.duration > 0:
        raise FleetError("--rate and --duration must be > 0")
    from afcbench.launcher import wait_for_tcp

    endpoint = _free_endpoint()
    period_us = 1e6 / args.rate
    router = subprocess.Popen(_cli("router", "--listen", endpoint))
    try:
        wait_for_tcp(endpoint, timeout_s=_START_TIMEOUT_S)
        with tempfile.TemporaryDirectory() as tmp:
            load_before = os.getloadavg()[0]
            baseline = _phase(endpoint, ["fleet-base"], args, Path(tmp))
            load_between = os.getloadavg()[0]
            fleet = _phase(endpoint, [f"fleet{i}" for i in range(args.benches)], args, Path(tmp))
            load_after = os.getloadavg()[0]
    finally:
        _stop([router])
    return {
        "benchmark": "fleet",
        "rate_hz": args.rate,
        "duration_s": args.duration,
        "benches": args.benches,
        "baseline": baseline[0],
        "fleet": fleet,
        "fleet_summary": _summary(fleet, period_us=period_us),
        "saturation_rule": f"a bench's p99 latency above Ts ({period_us:.0f} us) or more than 1 % of periods missed",
        "cpus": os.cpu_count(),
        "load_average_1min": {"before": round(load_before, 2), "after_baseline": round(load_between, 2),
                              "after_fleet": round(load_after, 2)},
    }


def add_parser(benches: Any, *, run: Callable[[argparse.Namespace], int]) -> None:
    fleet = benches.add_parser("fleet", help="several benches on one router: latency p99 and misses per bench")
    fleet.add_argument("--benches", type=int, default=4, metavar="N", help="benches run together (default 4)")
    fleet.add_argument("--rate", type=float, default=400.0, metavar="HZ", help="sample rate of each (default 400)")
    fleet.add_argument("--duration", type=float, default=20.0, metavar="S",
                       help="wall seconds each phase is measured (default 20)")
    fleet.add_argument("--scenario", default="servo-bench", help="scenario every bench runs (default servo-bench)")
    fleet.set_defaults(func=run, bench_func=bench_fleet)
