"""``afcbench bench ...``: performance benchmarks that print JSON figures.

Each benchmark runs its baseline in the same process and run, so the figures can be
compared on whatever machine runs them.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

from afcbench.scenario import load_scenario
from afcbench.simulate import build_loop, simulate_run

__all__ = ["register"]

_BENCHES: dict[str, Any] = {}


def _bench_sim(args: argparse.Namespace) -> dict[str, Any]:
    scenario = load_scenario(
        args.scenario,
        overrides=[("duration", args.duration), ("controller.Ts", args.Ts), *args.overrides],
    ).runs()[0]
    n = int(round(scenario.duration / scenario.controller.Ts)) + 1

    # Baselines: the plant alone (constant input) and the controller alone (fixed measurement).
    emulated, controller = build_loop(scenario)
    plant = emulated.plant
    Ts = scenario.controller.Ts
    started = time.perf_counter()
    for k in range(n):
        plant.advance((k + 1) * Ts, 5.0 if (k // 20000) % 2 == 0 else -5.0)
    plant_rate = n / (time.perf_counter() - started)
    started = time.perf_counter()
    step = controller.step
    for k in range(n):
        step(k * Ts, 0.1, 0.0)
    controller_rate = n / (time.perf_counter() - started)

    plain = simulate_run(scenario)
    from afcbench.recording import RecordingWriter

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        with RecordingWriter(path) as writer:
            recorded = simulate_run(scenario, sink=writer)
        size = path.stat().st_size
    return {
        "benchmark": "sim",
        "scenario": scenario.name,
        "simulated_s": scenario.duration,
        "Ts": scenario.controller.Ts,
        "steps": n,
        "closed_loop_steps_per_s": round(plain.steps_per_s),
        "closed_loop_wall_s": round(plain.wall_time_s, 3),
        "with_mcap_steps_per_s": round(recorded.steps_per_s),
        "with_mcap_wall_s": round(recorded.wall_time_s, 3),
        "mcap_bytes": size,
        "mcap_bytes_per_sample": round(size / n, 1),
        "baseline_plant_alone_steps_per_s": round(plant_rate),
        "baseline_controller_alone_steps_per_s": round(controller_rate),
        "target_steps_per_s": 300_000,
        "target_with_mcap_steps_per_s": 60_000,
    }


def _bench_sweep(args: argparse.Namespace) -> dict[str, Any]:
    """The batch engine of ``afcbench sweep`` against the scalar engine, in the same run."""
    import os

    import numpy as np

    from afcbench.batch import make_variants, simulate_batch, sweep_sources

    base = load_scenario(
        args.scenario,
        overrides=[("duration", args.duration), ("controller.Ts", args.Ts), *args.overrides],
    )
    assignments = [(("controller.P", float(f"{P:.4g}")),) for P in np.geomspace(0.5, 50.0, args.variants)]
    scenarios = [v.scenario for v in make_variants(sweep_sources(base), assignments)]
    load_before = os.getloadavg()[0]
    batch = simulate_batch(scenarios, jobs=args.jobs)
    scalar = simulate_run(scenarios[0])
    first = batch.metrics[0]
    return {
        "benchmark": "sweep",
        "scenario": base.name,
        "variants": len(scenarios),
        "simulated_s": base.duration,
        "Ts": base.controller.Ts,
        "samples_per_run": scalar.samples,
        "run_steps": batch.run_steps,
        "jobs": args.jobs,
        "vectors": batch.vectors,
        "batch_wall_s": round(batch.wall_time_s, 3),
        "batch_run_steps_per_s": round(batch.run_steps_per_s),
        "scalar_steps_per_s": round(scalar.steps_per_s),
        "ratio": round(batch.run_steps_per_s / scalar.steps_per_s, 4),
        "first_variant_iae_batch": first.iae,
        "first_variant_iae_scalar": scalar.iae,
        "load_average_1min": round(load_before, 2),
        "target_run_steps_per_s": 3_000_000,
        "target_ratio": 10,
    }


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser("bench", help="performance benchmarks (print JSON)")
    benches = parser.add_subparsers(dest="bench", metavar="BENCH", required=True)
    sim = benches.add_parser("sim", help="offline controller+plant steps per second, with and without MCAP")
    sim.add_argument("--scenario", default="paper-fig6", help="scenario (default paper-fig6, its first run)")
    sim.add_argument("--duration", type=float, default=30.0, help="simulated seconds (default 30)")
    sim.add_argument("--Ts", type=float, default=1e-4, help="sample period (default 1e-4)")
    sim.add_argument("--set", dest="overrides", action="append", default=[], type=_override, metavar="KEY=VALUE")
    sim.set_defaults(func=_run, bench_func=_bench_sim)
    _BENCHES["sim"] = sim
    sweep = benches.add_parser("sweep", help="batch-engine run-steps per second (afcbench sweep) vs the scalar engine")
    sweep.add_argument("--scenario", default="paper-fig6", help="scenario (default paper-fig6, its base)")
    sweep.add_argument("--variants", type=int, default=1000, help="runs in the batch, P spread over 0.5..50 (default 1000)")
    sweep.add_argument("--duration", type=float, default=10.0, help="simulated seconds per run (default 10)")
    sweep.add_argument("--Ts", type=float, default=1e-4, help="sample period (default 1e-4)")
    sweep.add_argument("--jobs", type=int, default=1, help="worker processes (default 1)")
    sweep.add_argument("--set", dest="overrides", action="append", default=[], type=_override, metavar="KEY=VALUE")
    sweep.set_defaults(func=_run, bench_func=_bench_sweep)
    from afcbench.commands import bench_loop

    bench_loop.add_parser(benches, run=_run)
    from afcbench.commands import bench_host

    bench_host.add_parser(benches, run=_run)
    from afcbench.commands import bench_fleet

    bench_fleet.add_parser(benches, run=_run)


def _override(text: str) -> tuple[str, Any]:
    from afcbench.scenario import parse_override

    return parse_override(text)


def _run(args: argparse.Namespace) -> int:
    print(json.dumps(args.bench_func(args), indent=2))
    return 0
