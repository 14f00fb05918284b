"""``afcbench emulator``: the plant emulator as a bench process over Zenoh."""

from __future__ import annotations

import argparse
import logging
import threading
from pathlib import Path
from typing import Any

from afcbench.cli_args import add_scenario_arguments, scenario_from_args
from afcbench.keys import Key
from afcbench.link.factory import Transport, add_link_arguments, loop_node_config, open_plant_link
from afcbench.link.zenoh import SupervisoryChannel
from afcbench.messages import FrictionPut
from afcbench.node import BenchNode, add_lossless_argument, add_node_arguments, add_realtime_arguments, stop_after, stop_on_signals, write_json
from afcbench.rt import cpu_latency_request, try_realtime
from plant_emulator.emulator import ClockMode, Emulator, EmulatorOptions, default_watchdog_s

__all__ = ["register", "run"]

_log = logging.getLogger(__name__)

ROLE = "emulator"


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "emulator", help="the real-time plant emulator (publishes plant/state every Ts)",
        description="Run the plant of a scenario in real time (or lockstep) behind Zenoh.",
    )
    add_scenario_arguments(parser, optional=True, runs=True)
    parser.add_argument("--clock", choices=[c.value for c in ClockMode], default=ClockMode.WALL.value,
                        help="wall: real time; lockstep: one Ts per command, reproducible (default wall)")
    parser.add_argument("--watchdog", type=float, default=None, metavar="MS",
                        help="apply u = 0 after this many ms without a valid command (default 20, or 5 Ts if longer)")
    parser.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S wall seconds")
    parser.add_argument("--stats-json", type=Path, default=None, metavar="FILE",
                        help="write the whole run's timing figures to FILE at exit")
    add_link_arguments(parser)
    add_realtime_arguments(parser)
    add_lossless_argument(parser)
    add_node_arguments(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    scenario, explicit = scenario_from_args(args)
    watchdog_s = None if args.watchdog is None else args.watchdog / 1e3
    if watchdog_s is not None and watchdog_s <= 0:
        raise SystemExit("afcbench emulator: error: --watchdog must be > 0 ms")
    options = EmulatorOptions(
        clock=ClockMode(args.clock),
        watchdog_s=watchdog_s,
        run_until=scenario.duration if explicit else None,
        reactive=True,  # act on commands from the link's receiving thread
    )
    stop = threading.Event()
    config = loop_node_config(args, listens=False)
    with BenchNode(role=ROLE, bench=args.bench, config=config, lossless=args.lossless) as node, stop_on_signals(stop):
        link = open_plant_link(args, session=node.session, bench=node.bench)
        friction = SupervisoryChannel(node.session, bench=node.bench, keys=[Key.FRICTION])
        try:
            emulator = Emulator(
                scenario,
                link=link,
                friction_puts=lambda: [m for _, m in friction.drain() if isinstance(m, FrictionPut)],
                publish_stats=node.put,
                rejected_elsewhere=lambda: sum(friction.rejected.values()),
                # In CAN mode the states travel as frames: mirror them on Zenoh for the
                # dashboard and the recorder (observers only; the loop runs on the bus).
                mirror_state=node.put if Transport(args.transport) is Transport.CAN else None,
                options=options,
            )
            _log.info(
                "emulator: %s (%s), Ts = %g s, clock %s, watchdog %.0f ms, bench %s%s",
                scenario.name, scenario.plant.model.value, scenario.controller.Ts, options.clock.value,
                1e3 * (watchdog_s or default_watchdog_s(scenario.controller.Ts)), node.bench,
                f", {scenario.duration:g} s of plant time" if explicit else ", until stopped",
            )
            try_realtime(cpu=args.cpu, fifo_priority=args.fifo)
            stop_after(stop, args.duration)
            with cpu_latency_request(args.cpu_dma_latency):
                totals = emulator.run(stop)
        finally:
            friction.close()
            link.close()
    _log.info(
        "emulator: %d samples at %.1f Hz, latency p50 %.0f us p99 %.0f us, %d deadline misses "
        "(after %d start-up samples), %d rejected, %d watchdog faults",
        totals.samples, totals.rate_hz, totals.latency_p50_us, totals.latency_p99_us,
        totals.deadline_misses, totals.startup_samples, totals.rejected, totals.watchdog_faults,
    )
    write_json(args.stats_json, totals.as_dict())
    return 0
