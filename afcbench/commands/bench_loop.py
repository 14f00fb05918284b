"""``afcbench bench loop``: the live bench's timing, with real processes over a real link."""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["add_parser", "bench_loop"]


def bench_loop(args: argparse.Namespace) -> dict[str, Any]:
    """The real bench (router, controller, emulator as processes) for a while; its figures."""
    import socket
    import subprocess
    import sys

    from afcbench.launcher import wait_for_tcp

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    Ts = 1.0 / args.rate
    lockstep = args.clock == "lockstep"
    # Lockstep runs as fast as it can: a long scenario, stopped after --duration wall seconds.
    overrides = ["--set", f"controller.Ts={Ts!r}", "--set", f"duration={1e6 if lockstep else args.duration + 5}"]
    scenario = [args.scenario, *overrides]
    common = ["--bench", "benchloop", "--connect", endpoint, "-q"]

    def cli(*words: str) -> list[str]:
        return [sys.executable, "-m", "afcbench.cli", *words]

    with tempfile.TemporaryDirectory() as tmp:
        emulator_json = Path(tmp) / "emulator.json"
        controller_json = Path(tmp) / "controller.json"
        processes = [subprocess.Popen(cli("-q", "router", "--listen", endpoint))]
        try:
            wait_for_tcp(endpoint, timeout_s=10.0)
            processes.append(subprocess.Popen(cli("-q", "controller", *scenario, *common[:4], "--stats-json", str(controller_json))))
            time.sleep(0.5)
            emulator = subprocess.Popen(cli("-q", "emulator", *scenario, *common[:4], "--clock", args.clock,
                                            "--duration", str(args.duration), "--stats-json", str(emulator_json)))
            processes.append(emulator)
            emulator.wait(args.duration + 60)
        finally:
            for process in reversed(processes):
                if process.poll() is None:
                    process.terminate()
                    process.wait(10)
        emulator_totals = json.loads(emulator_json.read_text())
        controller_totals = json.loads(controller_json.read_text()) if controller_json.exists() else {}
    return {
        "benchmark": "loop",
        "transport": args.transport,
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
        "watchdog_faults": emulator_totals["watchdog_faults"],
        "controller_compute_p50_us": controller_totals.get("latency_p50_us"),
        "controller_compute_p99_us": controller_totals.get("latency_p99_us"),
        "targets": {"400 Hz": "no miss in 60 s, p99 <= 500 us", "1 kHz": "misses <= 0.1 %, p99 <= 500 us",
                    "lockstep": ">= 3000 steps/s"},
    }



def add_parser(benches: Any, *, run: Callable[[argparse.Namespace], int]) -> None:
    loop = benches.add_parser("loop", help="the live bench's sensor-to-actuator latency and deadline misses")
    loop.add_argument("--rate", type=float, default=400.0, metavar="HZ", help="sample rate (default 400, the paper's)")
    loop.add_argument("--duration", type=float, default=10.0, metavar="S", help="wall seconds measured (default 10)")
    loop.add_argument("--clock", choices=["wall", "lockstep"], default="wall")
    loop.add_argument("--transport", choices=["zenoh"], default="zenoh")
    loop.add_argument("--scenario", default="servo-bench", help="scenario run by the bench (default servo-bench)")
    loop.set_defaults(func=run, bench_func=bench_loop)
